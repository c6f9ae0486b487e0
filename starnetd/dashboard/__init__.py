"""The live fleet dashboard (``starnetd dashboard``): a web page over the client library."""

from starnetd.dashboard.server import Dashboard, DashboardConfig

__all__ = ["Dashboard", "DashboardConfig"]
