"""Device links: one interface per device (the twin serves the same protocols on loopback)."""
