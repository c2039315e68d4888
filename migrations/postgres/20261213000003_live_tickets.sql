-- Single-use tickets for browser WebSockets (browsers cannot set headers).
-- Stored in the database, not in memory, so any server of a deployment can redeem them.
CREATE TABLE live_tickets (
    ticket_hash  BYTEA PRIMARY KEY,
    room_id      TEXT NOT NULL REFERENCES rooms(id) ON DELETE CASCADE,
    -- Unix seconds (wall clock: tickets are about people, not scan time).
    expires_at   DOUBLE PRECISION NOT NULL
);
