"""acch-servo services."""
