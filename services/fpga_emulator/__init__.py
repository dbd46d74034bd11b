"""The FPGA emulator: stands in for the FPGA boards on the CAN bus, with real wire timing."""
