"""The simulator: tunnel world, sensors, rendering, and the closed loop that drives the onboard stack."""
