//! Hokuyo devices on USB serial (CDC-ACM, e.g. `/dev/ttyACM0`): the port opened and set
//! raw (8N1, no flow control) with `serialport`, and bridged to an in-memory async stream
//! so the SCIP driver runs on it exactly as on a TCP connection.
//!
//! `serialport` is blocking, so two small threads per open port carry the bytes: one
//! reads the device (waking at least every [`POLL`] to see whether the driver has gone)
//! and one writes the driver's commands. When the device fails (unplugged: a read
//! error) the driver's reads end, and its session ends and reconnects as on TCP; when
//! the driver drops the stream both threads end and the port is closed. A CDC-ACM
//! device ignores the baud rate; a real UART adapter needs the device's (URG: 115200).

use std::io::{Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};

/// Longest a read of the device blocks before the reader looks whether to stop.
const POLL: Duration = Duration::from_millis(100);
/// Bytes in flight between the threads and the driver, each way.
const PIPE_BYTES: usize = 64 * 1024;

/// The scheme of a serial address in `gateway.toml`: `serial:///dev/ttyACM0`.
pub const SCHEME: &str = "serial://";

/// The device path of a `serial://` address, if it is one.
pub fn device_path(address: &str) -> Option<&str> {
    address.strip_prefix(SCHEME)
}

/// Opens the serial device at `path` and returns the driver's end of the bridge.
pub async fn open(path: &str, baud: u32) -> std::io::Result<DuplexStream> {
    let opened = {
        let path = path.to_string();
        tokio::task::spawn_blocking(move || {
            serialport::new(&path, baud).timeout(POLL).open_native()
        })
        .await
        .map_err(std::io::Error::other)?
    };
    let mut reader_port = opened.map_err(std::io::Error::from)?;
    let mut writer_port = reader_port
        .try_clone_native()
        .map_err(std::io::Error::from)?;
    let (driver_end, bridge_end) = tokio::io::duplex(PIPE_BYTES);
    let (mut from_driver, mut to_driver) = tokio::io::split(bridge_end);
    let runtime = tokio::runtime::Handle::current();
    let stopped = Arc::new(AtomicBool::new(false));
    let name = format!("serial {path}");

    let (reader_runtime, reader_stopped, reader_name) =
        (runtime.clone(), stopped.clone(), name.clone());
    std::thread::Builder::new()
        .name("serial-read".into())
        .spawn(move || {
            let mut chunk = [0u8; 4096];
            while !reader_stopped.load(Ordering::Acquire) {
                match reader_port.read(&mut chunk) {
                    Ok(0) => break,
                    Ok(n) => {
                        if reader_runtime
                            .block_on(to_driver.write_all(&chunk[..n]))
                            .is_err()
                        {
                            break;
                        }
                    }
                    Err(e) if is_retry(&e) => {}
                    Err(e) => {
                        tracing::warn!("{reader_name}: read failed: {e}");
                        break;
                    }
                }
            }
            // The driver's reads end: its session ends and it reconnects.
            let _ = reader_runtime.block_on(to_driver.shutdown());
            reader_stopped.store(true, Ordering::Release);
        })?;
    std::thread::Builder::new()
        .name("serial-write".into())
        .spawn(move || {
            let mut chunk = [0u8; 4096];
            loop {
                // 0: the driver dropped its end (after its last command, e.g. `QT`).
                let n = match runtime.block_on(from_driver.read(&mut chunk)) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => n,
                };
                if let Err(e) = write_patiently(&mut writer_port, &chunk[..n], &stopped) {
                    tracing::warn!("{name}: write failed: {e}");
                    break;
                }
            }
            let _ = writer_port.flush();
            stopped.store(true, Ordering::Release);
        })?;
    Ok(driver_end)
}

/// A timeout of the port's poll, or a signal: try again.
fn is_retry(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::TimedOut | std::io::ErrorKind::Interrupted
    )
}

/// Writes all of `bytes`, waiting out the port's timeouts until the reader has stopped.
fn write_patiently(
    port: &mut impl Write,
    mut bytes: &[u8],
    stopped: &AtomicBool,
) -> std::io::Result<()> {
    while !bytes.is_empty() {
        match port.write(bytes) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => bytes = &bytes[n..],
            Err(e) if is_retry(&e) && !stopped.load(Ordering::Acquire) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}
