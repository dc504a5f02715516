"""shield-data: SHIELD insertion learning toolkit."""
