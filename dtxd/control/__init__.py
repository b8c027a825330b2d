"""The 15 Hz control core: read -> update -> write, usable without Zenoh."""
