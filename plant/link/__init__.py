"""Links of the plant to the outside world (UDP, CAN, XCP)."""
