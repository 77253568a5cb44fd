"""The physical twin: the core World (SUMO, channel, tasks, phases) and the clock, over Zenoh."""
