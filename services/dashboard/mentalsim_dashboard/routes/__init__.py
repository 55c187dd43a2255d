"""One router module per panel's data: campaigns (curve, preferences, Table 2), factory, models."""
