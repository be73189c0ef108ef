import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from edge_agent import cli as cli_mod  # noqa: E402
from edge_agent.plugins import PluginHost  # noqa: E402


@pytest.fixture
def host():
    """Built-ins from entry points plus the deterministic test plugins."""
    import fakeplugins

    h = PluginHost(strict=False)
    h.load_entrypoints()
    h.add(fakeplugins, name="fakeplugins", origin="tests")
    return h


@pytest.fixture
def cli_host(host):
    cli_mod.set_host(host)
    yield host
    cli_mod.set_host(None)
