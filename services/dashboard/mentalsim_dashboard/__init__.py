"""The dashboard service: a read-only web page of the factory's progress (issue 8)."""
