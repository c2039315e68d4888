-- Webhook subscriptions of a room and their durable outbox (issue 19). A delivery
-- row is written with the zone event, in the worker's results transaction, so an
-- event is never lost between being made and being sent; the dispatcher sends
-- due rows, at least once, with exponential backoff, until delivered or dead.
CREATE TABLE webhooks (
    id          TEXT PRIMARY KEY,
    room_id     TEXT NOT NULL REFERENCES rooms(id) ON DELETE CASCADE,
    url         TEXT NOT NULL,
    -- The signing secret (HMAC needs it in the clear; the API shows it once).
    secret      TEXT NOT NULL,
    created_at  TEXT NOT NULL
);
CREATE INDEX webhooks_by_room ON webhooks (room_id);

CREATE TABLE webhook_deliveries (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    webhook_id      TEXT NOT NULL REFERENCES webhooks(id) ON DELETE CASCADE,
    -- The zone event's id: the idempotency key.
    event_id        TEXT NOT NULL,
    -- The JSON body sent.
    body            TEXT NOT NULL,
    state           TEXT NOT NULL CHECK (state IN ('pending', 'delivered', 'dead')),
    attempts        INTEGER NOT NULL DEFAULT 0,
    -- Unix seconds (wall clock) of the next attempt.
    next_attempt_at REAL NOT NULL DEFAULT 0,
    last_error      TEXT,
    -- Unix seconds (wall clock) when it was delivered or declared dead.
    finished_at     REAL,
    UNIQUE (webhook_id, event_id)
);
-- A subscription's due deliveries, its counts and its cap (the dispatcher's reads).
CREATE INDEX webhook_deliveries_due ON webhook_deliveries (webhook_id, state, next_attempt_at);
-- Retention of delivered rows.
CREATE INDEX webhook_deliveries_finished ON webhook_deliveries (state, finished_at);
