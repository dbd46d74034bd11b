"""The CAN link between the gateway and the FPGA boards (ARCHITECTURE §6, docs/can-protocol.md).

Modules: :mod:`frame` (a bus-neutral frame), :mod:`wiretime` (exact bit counts and wire time),
:mod:`protocol` (identifiers, payload layouts, tiling, bit-packing, checksums), :mod:`dbc`
(generator of ``acoustrap.dbc``), :mod:`board` (what one FPGA board does with the frames),
:mod:`transfer` (what the gateway does to get one hologram committed), :mod:`faults`,
:mod:`busclock` and :mod:`emulator` (the emulated boards behind a simulated wire),
:mod:`simbus` (that wire in-process on a virtual clock, for tests and the benchmark's model),
:mod:`bus` (python-can ``Bus`` from configuration, and the link over it).
"""
