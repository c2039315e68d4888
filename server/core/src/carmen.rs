//! CARMEN laser logs: `FLASER` lines parsed into scans with their poses.
