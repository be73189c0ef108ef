"""edge-agent: headless, plugin-based recording agent for Reach-to-Grasp workstations."""

__version__ = "0.1.0"
