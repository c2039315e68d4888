-- Zones and counting lines of a room (issue 19), versioned: a zone's id is stable,
-- and every create, change and delete closes the current version and (but for a
-- delete) adds the next, so the definitions valid at any time can be read back.
CREATE TABLE zones (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    room_id     TEXT NOT NULL REFERENCES rooms(id) ON DELETE CASCADE,
    created_at  TEXT NOT NULL,
    -- Set once deleted; its versions stay for history.
    deleted_at  TEXT
);
CREATE INDEX zones_by_room ON zones (room_id, id);

CREATE TABLE zone_versions (
    zone_id     INTEGER NOT NULL REFERENCES zones(id) ON DELETE CASCADE,
    version     INTEGER NOT NULL,
    -- The definition as JSON (core `ZoneDefinition` without its id).
    definition  TEXT NOT NULL,
    -- RFC 3339 (UTC, milliseconds: compares as text) from which it was current.
    valid_from  TEXT NOT NULL,
    -- When the next version or the deletion replaced it; NULL while current.
    valid_to    TEXT,
    PRIMARY KEY (zone_id, version)
);
