"""gsdt_core: the GSDT network, the online tracker and the offline tools (no web framework here)."""

__version__ = "0.1.0"
