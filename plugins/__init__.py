"""Built-in plugins of edge-agent (installed as `edge_agent_plugins`).

Each module is one entry point in pyproject.toml and talks to the core only through
`edge_agent.hookspecs` and `edge_agent.types`, exactly as a third-party package would.
"""
