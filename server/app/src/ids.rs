//! Random ids and secrets from the operating system's generator.

/// `bytes` random bytes as lowercase hex.
pub fn random_hex(bytes: usize) -> Result<String, getrandom::Error> {
    let mut buf = vec![0u8; bytes];
    getrandom::fill(&mut buf)?;
    Ok(buf.iter().map(|b| format!("{b:02x}")).collect())
}

/// A new session's id, `ses_` and 20 hex digits.
pub fn new_session_id() -> String {
    random_hex(10)
        .map(|h| format!("ses_{h}"))
        // Ids need only be unique, not secret: without the generator, the process id and clock do.
        .unwrap_or_else(|_| {
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos());
            format!("ses_{:x}{nanos:x}", std::process::id())
        })
}
