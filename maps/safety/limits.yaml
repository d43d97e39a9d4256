# The bench's own protection limits (rt_worker/safety.py): every run gets these; a scenario adds its own.
# Levels: warning = event; alarm = controlled safe stop (aborted); shutdown = fast safe stop (aborted).
# hold_s: how long the value must stay outside before it trips (a one-tick spike is not an alarm).
# Every key is required; an unknown key, a missing one or a non-finite value is an error.
ramp_nm_s: 2000.0             # input torque ramp of a controlled stop [N m/s]
estop_decel_mps2: 4.0         # fast stop (e-stop, shutdown, fault, nonfinite): output dynos at most this, at the wheel radius
stop_decel_mps2: 2.0          # controlled stop (end, operator stop, alarm, watchdog): the same, gentler
dyno_accel_max_rad_s2: 2000.0 # slew limit of every output dyno speed setpoint (normal runs stay under ~800)
setpoint_margin_rad_s: 10.0   # output dyno speed setpoints stay this far inside the output speed shutdown band
rest_speed_rad_s: 0.5         # "at rest": both measured output dyno speeds under this ...
rest_time_s: 0.5              # ... for this long (and the input torque setpoint zero)
limits:
  - {channel: engine_speed_rpm, level: warning, high: 6600.0, hold_s: 0.05}
  - {channel: engine_speed_rpm, level: alarm, high: 7000.0, hold_s: 0.02}
  - {channel: engine_speed_rpm, level: shutdown, high: 7500.0}
  - {channel: input_torque_setpoint_nm, level: alarm, low: -400.0, high: 600.0, hold_s: 0.05}
  - {channel: input_shaft_torque_nm, level: shutdown, low: -1200.0, high: 1200.0, hold_s: 0.005}
  - {channel: halfshaft_torque_left_nm, level: alarm, low: -4500.0, high: 4500.0, hold_s: 0.02}
  - {channel: halfshaft_torque_right_nm, level: alarm, low: -4500.0, high: 4500.0, hold_s: 0.02}
  - {channel: output_dyno_speed_left_rad_s, level: shutdown, low: -150.0, high: 250.0}
  - {channel: output_dyno_speed_right_rad_s, level: shutdown, low: -150.0, high: 250.0}
