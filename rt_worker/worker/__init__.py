"""Real-time worker: the 4 kHz tick loop and its I/O (CAN bus nodes)."""
