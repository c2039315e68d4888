//! Straight-line maps of the static surroundings.
