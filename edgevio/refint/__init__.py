"""The integer reference interpreter: the specification of every integer step."""
