"""reachaudit: reachability-based safety audits of robot flight logs."""

__version__ = "0.1.0"
