"""The plant's link to the bench: the UDP datagram protocol and its codec, the CAN database,
codec and E2E protection, the transports (UDP, CAN, in-process), the server (watchdog, safe
state, clock modes and pacing), the client, HMAC authentication and the engine/vehicle
coupling. No physics here: the server steps whatever plant it is given.

See ``plant/link/PROTOCOL.md`` for the wire formats.
"""
