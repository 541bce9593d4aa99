"""An emulator of the arm's hardware: a Dynamixel Protocol 2.0 bus and the Arduino lever sensor, served on
pseudo-terminals with MuJoCo physics behind them (``lever-flow emulate``)."""
