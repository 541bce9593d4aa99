"""The real OpenMANIPULATOR-X: its servo bus (``dynamixel_sdk``), the Arduino lever sensor, the safety
rules, and a ``LeverSim`` back-end over them (``hardware_env``)."""
