"""End-to-end reproductions of the method's case studies (``lerobot-safety reproduce <study>``)."""

STUDIES = ("thermal_unicycle",)
