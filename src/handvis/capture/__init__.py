"""``handvis capture``: 3D hands from synchronised, calibrated videos."""
