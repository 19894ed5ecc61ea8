"""sitelens: live, measured answers from construction site data."""
__version__ = "0.1.0"
