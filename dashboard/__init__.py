"""The browser dashboard: a viser 3D arena, fleet and vehicle panels, and fault controls.

``dashboard.state`` is the pure, unit-tested core; ``dashboard.app`` the Zenoh + viser shell;
``dashboard.command`` the `arena dashboard` subcommand.
"""
