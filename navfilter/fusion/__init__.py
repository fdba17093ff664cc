"""navfilter.fusion."""
