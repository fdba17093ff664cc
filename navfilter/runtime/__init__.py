"""navfilter.runtime."""
