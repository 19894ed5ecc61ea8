"""Pure geometry on numpy: homographies, cameras, frames of reference, earth coordinates."""
