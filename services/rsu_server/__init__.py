"""One RSU edge server: its backlog and processing rate (eqs. 3 and 5), answered over Zenoh."""
