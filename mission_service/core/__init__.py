"""The pure core: terrain, planning, guidance, MPC, setpoint conversion, mission logic.

Nothing in this package performs I/O, reads a clock, starts a thread or keeps a global.
"""
