-- Duplicates are found by the journal writer, the only writer of scans, with a
-- lookup on scans_by_stamp before each insert. A unique index as well cost every
-- commit one more page written to the WAL (about a fifth of the journal's write
-- volume at 30 live rooms) for a check the lookup already makes.
DROP INDEX scans_dedupe;
