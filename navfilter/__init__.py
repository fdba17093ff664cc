"""navfilter: continuous sonar-landmark navigation for small underwater vehicles."""

__version__ = "0.1.0"
