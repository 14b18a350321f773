"""The session: the whole procedure over real or simulated devices, with its event log."""
