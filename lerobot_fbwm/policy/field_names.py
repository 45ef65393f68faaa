"""Names of fbwm config fields that results files carry, without importing LeRobot or torch: the bench
renders a report from ``results.json`` with neither installed."""

# The config field that holds the guidance strength of each guidance form (guidance.py).
STRENGTH_FIELD = {"score": "guidance_scale", "step": "guidance_step"}
