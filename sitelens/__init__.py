"""sitelens: live, measured answers from construction site data."""
import os

# COLMAP's log (glog, configured when pycolmap loads) flushes its files at once rather than
# every 30 s, so that the extraction and matching bars (reconstruct/colmap_log.py) move as
# COLMAP works; a value the user set wins
os.environ.setdefault("GLOG_logbufsecs", "0")

__version__ = "0.1.0"
