"""File and text formats of the service (calibration protocols, ...)."""
