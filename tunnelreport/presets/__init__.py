"""TOML presets shipped with the package (tunnel/, rig/, sim/, planner/)."""
