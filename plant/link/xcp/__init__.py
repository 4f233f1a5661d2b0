"""XCP on Ethernet slave of the plant's ECU (ASAM MCD-1 XCP 1.x).

:mod:`plant.link.xcp.codec` is the pure codec (no sockets); :mod:`plant.link.xcp.slave` the
command processor and DAQ on the ECU memory image; :mod:`plant.link.xcp.server` the UDP/TCP
socket loop.
"""
