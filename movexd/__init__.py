"""movexd: the Movex hip exoskeleton control daemon."""

__version__ = "0.1.0"
