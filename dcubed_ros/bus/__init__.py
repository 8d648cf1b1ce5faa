"""Dynamixel Protocol 2.0 for the LEAP hand: the hand client on dynamixel-sdk, and a simulated bus that
answers real packets behind a fake serial port (``sim:`` port names) or a pseudo-terminal."""
