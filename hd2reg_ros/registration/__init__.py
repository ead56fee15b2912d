"""registration layer."""
