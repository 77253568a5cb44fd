"""A vehicle host: one or more vehicles' D3QN agents (the core's AgentPool), their local CPU and queue."""
