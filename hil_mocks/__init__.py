"""Hardware-in-the-loop mocks that speak the real protocols; shipped, used by demo and tests."""
