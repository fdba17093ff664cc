"""navfilter.core."""
