"""Pure geometry: the CMM cell model and collision checks (no protocol, no cameras)."""
