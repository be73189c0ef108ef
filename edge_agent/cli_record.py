"""Recording commands: demo, record, process, sessions, export (filled in by the core work)."""
