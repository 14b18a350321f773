"""The procedure's spine: the ports the loop and the session call, pre- and intra-operative."""
