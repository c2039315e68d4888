-- A ticket is bound to the token that asked for it (NULL: the admin token) and dies
-- with it: revoking the token deletes its unredeemed tickets, and a redeemed one is
-- refused once its token is revoked.
ALTER TABLE live_tickets ADD COLUMN token_id TEXT REFERENCES tokens(id) ON DELETE CASCADE;
