"""The gateway: packs phase-only holograms into CAN frames for the FPGA boards and commits them."""
