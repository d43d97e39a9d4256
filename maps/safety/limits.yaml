# The bench's own protection limits (rt_worker/safety.py): every run gets these; a scenario adds its own.
# Levels: warning = event; alarm = controlled safe stop (aborted); shutdown = fast safe stop (aborted).
# hold_s: how long the value must stay outside before it trips (a one-tick spike is not an alarm).
ramp_nm_s: 2000.0      # input torque ramp of a controlled stop [N m/s]
decel_rad_s2: 40.0     # output dyno deceleration bound [rad/s^2] (~12 m/s^2 at the wheel)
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
