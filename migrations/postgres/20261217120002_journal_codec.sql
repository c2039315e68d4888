-- The journal's ranges and intensities in the compact, lossless codec
-- (lidarspace_core::codec: whole millimetres as zig-zag deltas in zstd, raw f32
-- otherwise; every value decodes to the bits the gateway sent). `codec` says how a
-- row's blobs are written: 0 = little-endian f32 per beam (every row written before
-- this migration, read as they are), 1 = lidarspace_core::codec.
ALTER TABLE scans ADD COLUMN codec BIGINT NOT NULL DEFAULT 0;
