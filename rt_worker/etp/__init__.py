"""Engine torque pulse identification (offline tooling, never inside the RT loop): the measurement
stand-in, import of measured crank-resolved torque, grey-box identification of the crank-angle maps,
validation on held-out points (DESIGN 3.2, paper section C, Fig. 4)."""
