//! The bounded on-disk spool: every scan is appended here before it is posted, and
//! freed only when the server has acknowledged it (a 202).
//!
//! A directory of segment files `{id:016}.seg`, each a sequence of records
//! `u32 length LE, u32 CRC-32 of the payload LE, payload`, plus a file `ack` naming the
//! position (segment, byte offset) up to which records are acknowledged. Payloads are
//! opaque bytes. On open, a torn or corrupt tail (a crash mid-write) is cut off; everything
//! before it survives restarts. When the spool would exceed its byte cap the oldest
//! segment is deleted and its unacknowledged records are counted as dropped.

use std::collections::VecDeque;
use std::fs::{self, File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Bytes of a record's header.
const HEADER_BYTES: u64 = 8;
/// The largest payload accepted (a scan of 10 000 beams with intensities is ~80 KB).
pub const MAX_RECORD_BYTES: usize = 4 * 1024 * 1024;

/// Where a record ends: the position to acknowledge.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Position {
    pub segment: u64,
    pub offset: u64,
}

/// Records read from the spool's front.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Peeked {
    /// Payloads in the order they were pushed.
    pub payloads: Vec<Vec<u8>>,
    /// Acknowledge this to free them.
    pub end: Option<Position>,
}

/// One segment file.
#[derive(Debug)]
struct Segment {
    id: u64,
    /// Byte offset of each record's start.
    starts: Vec<u64>,
    /// The file's length.
    bytes: u64,
}

/// The spool (see the module doc).
#[derive(Debug)]
pub struct Spool {
    dir: PathBuf,
    /// Cap on the segment files' total bytes.
    max_bytes: u64,
    /// A segment is closed and a new one begun beyond this size.
    segment_bytes: u64,
    /// Oldest first; the front holds the acknowledged position, the back is written.
    segments: VecDeque<Segment>,
    /// The back segment, open for appending.
    writer: Option<File>,
    /// Everything before this is acknowledged.
    ack: Position,
    /// Records of the front segment before `ack`.
    acked_in_front: usize,
    /// Sum of the segments' bytes.
    total_bytes: u64,
    /// Unacknowledged records deleted because the spool was full (since open).
    dropped: u64,
}

fn segment_path(dir: &Path, id: u64) -> PathBuf {
    dir.join(format!("{id:016}.seg"))
}

impl Spool {
    /// Opens (or creates) the spool in `dir`, holding at most `max_bytes` in segments of
    /// about `segment_bytes` (at most a quarter of the cap, so dropping one frees room).
    pub fn open(dir: &Path, max_bytes: u64, segment_bytes: u64) -> io::Result<Spool> {
        fs::create_dir_all(dir)?;
        let mut ids: Vec<u64> = fs::read_dir(dir)?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                name.strip_suffix(".seg")?.parse().ok()
            })
            .collect();
        ids.sort_unstable();
        let ack = read_ack(dir).unwrap_or(Position {
            segment: 0,
            offset: 0,
        });
        let mut segments = VecDeque::new();
        for id in ids {
            let path = segment_path(dir, id);
            if id < ack.segment {
                // Acknowledged entirely; its deletion was cut short by a crash.
                fs::remove_file(&path)?;
                continue;
            }
            segments.push_back(scan_segment(&path, id)?);
        }
        let mut spool = Spool {
            dir: dir.to_path_buf(),
            max_bytes: max_bytes.max(4 * HEADER_BYTES),
            segment_bytes: segment_bytes.clamp(HEADER_BYTES, (max_bytes / 4).max(HEADER_BYTES)),
            total_bytes: segments.iter().map(|s| s.bytes).sum(),
            segments,
            writer: None,
            ack,
            acked_in_front: 0,
            dropped: 0,
        };
        match spool.segments.front() {
            Some(front) if front.id == ack.segment => {
                spool.acked_in_front = front.starts.partition_point(|&s| s < ack.offset);
            }
            Some(front) => {
                spool.ack = Position {
                    segment: front.id,
                    offset: 0,
                }
            }
            None => {}
        }
        Ok(spool)
    }

    /// Appends one record, first dropping the oldest segments while it would not fit.
    pub fn push(&mut self, payload: &[u8]) -> io::Result<()> {
        if payload.len() > MAX_RECORD_BYTES {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "record too large",
            ));
        }
        let len = HEADER_BYTES + payload.len() as u64;
        let rotate = self
            .segments
            .back()
            .is_none_or(|s| s.bytes > 0 && s.bytes + len > self.segment_bytes);
        if rotate || self.writer.is_none() {
            self.open_writer(rotate)?;
        }
        while self.total_bytes + len > self.max_bytes && self.segments.len() > 1 {
            self.drop_front()?;
        }
        let mut record = Vec::with_capacity(len as usize);
        record.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        record.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
        record.extend_from_slice(payload);
        let (Some(writer), Some(back)) = (self.writer.as_mut(), self.segments.back_mut()) else {
            return Err(io::Error::other("spool has no segment to write"));
        };
        writer.write_all(&record)?;
        back.starts.push(back.bytes);
        back.bytes += len;
        self.total_bytes += len;
        Ok(())
    }

    /// Opens the back segment for appending, or a new one after it.
    fn open_writer(&mut self, new_segment: bool) -> io::Result<()> {
        if new_segment || self.segments.is_empty() {
            let id = self.segments.back().map_or(self.ack.segment, |s| s.id + 1);
            self.segments.push_back(Segment {
                id,
                starts: Vec::new(),
                bytes: 0,
            });
            if self.segments.len() == 1 {
                self.ack = Position {
                    segment: id,
                    offset: 0,
                };
                self.acked_in_front = 0;
            }
        }
        let id = self.segments.back().map_or(0, |s| s.id);
        self.writer = Some(
            OpenOptions::new()
                .create(true)
                .append(true)
                .open(segment_path(&self.dir, id))?,
        );
        Ok(())
    }

    /// Deletes the oldest segment, counting its unacknowledged records as dropped.
    fn drop_front(&mut self) -> io::Result<()> {
        let Some(front) = self.segments.pop_front() else {
            return Ok(());
        };
        self.dropped += (front.starts.len() - self.acked_in_front) as u64;
        self.total_bytes -= front.bytes;
        fs::remove_file(segment_path(&self.dir, front.id))?;
        if let Some(next) = self.segments.front() {
            self.ack = Position {
                segment: next.id,
                offset: 0,
            };
        }
        self.acked_in_front = 0;
        write_ack(&self.dir, self.ack)
    }

    /// Up to `max_records` unacknowledged records (fewer when `max_bytes` of payload is
    /// reached), oldest first.
    pub fn peek(&self, max_records: usize, max_bytes: usize) -> io::Result<Peeked> {
        let mut out = Peeked::default();
        let mut bytes = 0usize;
        let mut skip = self.acked_in_front;
        for segment in &self.segments {
            let starts = segment.starts.get(skip..).unwrap_or_default();
            skip = 0;
            if starts.is_empty() {
                continue;
            }
            let mut file = File::open(segment_path(&self.dir, segment.id))?;
            file.seek(SeekFrom::Start(starts[0]))?;
            for &start in starts {
                if out.payloads.len() >= max_records
                    || (bytes >= max_bytes && !out.payloads.is_empty())
                {
                    return Ok(out);
                }
                let payload = read_record(&mut file)?.ok_or_else(|| {
                    io::Error::new(io::ErrorKind::InvalidData, "spool record vanished")
                })?;
                let end = start + HEADER_BYTES + payload.len() as u64;
                bytes += payload.len();
                out.payloads.push(payload);
                out.end = Some(Position {
                    segment: segment.id,
                    offset: end,
                });
            }
        }
        Ok(out)
    }

    /// Frees every record up to `end` (from [`Peeked::end`]). A position already freed or
    /// dropped is ignored.
    pub fn ack(&mut self, end: Position) -> io::Result<()> {
        if end <= self.ack {
            return Ok(());
        }
        while self.segments.front().is_some_and(|s| s.id < end.segment) {
            let is_writer = self.segments.len() == 1;
            if is_writer {
                break;
            }
            if let Some(front) = self.segments.pop_front() {
                self.total_bytes -= front.bytes;
                fs::remove_file(segment_path(&self.dir, front.id))?;
            }
            self.acked_in_front = 0;
        }
        if let Some(front) = self.segments.front()
            && front.id == end.segment
        {
            self.acked_in_front = front.starts.partition_point(|&s| s < end.offset);
            self.ack = end;
        }
        write_ack(&self.dir, self.ack)
    }

    /// Makes the appended records durable against a power cut (they already survive a
    /// crash of the process).
    pub fn sync(&mut self) -> io::Result<()> {
        match &self.writer {
            Some(w) => w.sync_data(),
            None => Ok(()),
        }
    }

    /// Unacknowledged records.
    pub fn depth(&self) -> u64 {
        let total: usize = self.segments.iter().map(|s| s.starts.len()).sum();
        (total - self.acked_in_front) as u64
    }

    /// Bytes of the segment files.
    pub fn bytes(&self) -> u64 {
        self.total_bytes
    }

    /// Records dropped because the spool was full, since it was opened.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// Reads one record at the file's position: None at a clean end, an error when torn.
fn read_record(file: &mut File) -> io::Result<Option<Vec<u8>>> {
    let mut header = [0u8; HEADER_BYTES as usize];
    match file.read_exact(&mut header) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes([header[0], header[1], header[2], header[3]]) as usize;
    let crc = u32::from_le_bytes([header[4], header[5], header[6], header[7]]);
    if len > MAX_RECORD_BYTES {
        return Err(io::Error::new(io::ErrorKind::InvalidData, "record length"));
    }
    let mut payload = vec![0u8; len];
    file.read_exact(&mut payload)?;
    if crc32fast::hash(&payload) != crc {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            "record checksum",
        ));
    }
    Ok(Some(payload))
}

/// Indexes a segment's records, cutting off a torn or corrupt tail.
fn scan_segment(path: &Path, id: u64) -> io::Result<Segment> {
    let mut file = OpenOptions::new().read(true).write(true).open(path)?;
    let mut starts = Vec::new();
    let mut at = 0u64;
    loop {
        match read_record(&mut file) {
            Ok(Some(payload)) => {
                starts.push(at);
                at += HEADER_BYTES + payload.len() as u64;
            }
            Ok(None) => break,
            Err(e)
                if e.kind() == io::ErrorKind::UnexpectedEof
                    || e.kind() == io::ErrorKind::InvalidData =>
            {
                file.set_len(at)?;
                break;
            }
            Err(e) => return Err(e),
        }
    }
    // A header cut short reads as a clean end: cut whatever follows the last whole record.
    if file.metadata()?.len() != at {
        file.set_len(at)?;
    }
    Ok(Segment {
        id,
        starts,
        bytes: at,
    })
}

fn read_ack(dir: &Path) -> Option<Position> {
    let text = fs::read_to_string(dir.join("ack")).ok()?;
    let (segment, offset) = text.trim().split_once(' ')?;
    Some(Position {
        segment: segment.parse().ok()?,
        offset: offset.parse().ok()?,
    })
}

/// Replaces the `ack` file atomically (write, rename).
fn write_ack(dir: &Path, ack: Position) -> io::Result<()> {
    let tmp = dir.join("ack.tmp");
    fs::write(&tmp, format!("{} {}\n", ack.segment, ack.offset))?;
    fs::rename(tmp, dir.join("ack"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(i: u32) -> Vec<u8> {
        let mut r = i.to_le_bytes().to_vec();
        r.resize(100 + (i as usize % 7), i as u8);
        r
    }

    fn index(payload: &[u8]) -> u32 {
        u32::from_le_bytes([payload[0], payload[1], payload[2], payload[3]])
    }

    #[test]
    fn records_come_back_in_order_and_survive_a_reopen_until_acknowledged() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut spool = Spool::open(dir.path(), 1 << 20, 1000).expect("open");
        for i in 0..50 {
            spool.push(&record(i)).expect("push");
        }
        let first = spool.peek(20, usize::MAX).expect("peek");
        assert_eq!(
            first.payloads.iter().map(|p| index(p)).collect::<Vec<_>>(),
            (0..20).collect::<Vec<_>>()
        );
        spool.ack(first.end.expect("an end")).expect("ack");
        assert_eq!(spool.depth(), 30);
        drop(spool);

        let mut spool = Spool::open(dir.path(), 1 << 20, 1000).expect("reopen");
        assert_eq!(spool.depth(), 30);
        spool.push(&record(50)).expect("push after reopen");
        let rest = spool.peek(1000, usize::MAX).expect("peek");
        assert_eq!(
            rest.payloads.iter().map(|p| index(p)).collect::<Vec<_>>(),
            (20..51).collect::<Vec<_>>()
        );
        spool.ack(rest.end.expect("an end")).expect("ack");
        assert_eq!(spool.depth(), 0);
        // Acknowledged segments are deleted (only the one being written stays).
        let segments = fs::read_dir(dir.path()).expect("dir").filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.file_name().to_string_lossy().ends_with(".seg"))
        });
        assert_eq!(segments.count(), 1);
    }

    #[test]
    fn a_full_spool_drops_the_oldest_and_counts_them() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut spool = Spool::open(dir.path(), 4000, 1000).expect("open");
        for i in 0..200 {
            spool.push(&record(i)).expect("push");
            assert!(spool.bytes() <= 4000, "{} bytes", spool.bytes());
        }
        let kept = spool.peek(1000, usize::MAX).expect("peek");
        let indices: Vec<u32> = kept.payloads.iter().map(|p| index(p)).collect();
        assert_eq!(spool.dropped() + spool.depth(), 200);
        assert_eq!(indices.last(), Some(&199));
        assert!(
            indices.windows(2).all(|w| w[1] == w[0] + 1),
            "the newest, contiguous"
        );
        assert_eq!(indices[0] as u64, spool.dropped());
    }

    #[test]
    fn a_torn_tail_is_cut_off_and_everything_before_it_kept() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut spool = Spool::open(dir.path(), 1 << 20, 1 << 16).expect("open");
        for i in 0..10 {
            spool.push(&record(i)).expect("push");
        }
        drop(spool);
        let path = segment_path(dir.path(), 0);
        let mut bytes = fs::read(&path).expect("segment");
        bytes.extend_from_slice(&[50, 0, 0, 0, 1, 2]);
        fs::write(&path, &bytes).expect("tear");
        let mut spool = Spool::open(dir.path(), 1 << 20, 1 << 16).expect("reopen");
        assert_eq!(spool.depth(), 10);
        spool.push(&record(10)).expect("push");
        let all = spool.peek(100, usize::MAX).expect("peek");
        assert_eq!(
            all.payloads.iter().map(|p| index(p)).collect::<Vec<_>>(),
            (0..11).collect::<Vec<_>>()
        );
    }
}
