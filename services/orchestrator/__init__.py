"""The orchestrator: phase-change handling (scheduled or detected), twin jobs, metrics, and the REST API."""
