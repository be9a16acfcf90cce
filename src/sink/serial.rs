//! The serial sink: protocol bytes to a UART on a writer thread of its own.
//!
//! - Latest wins: [`SerialSink::send`] never blocks; it replaces a frame
//!   the writer has not started on (counted as dropped), so a slow line
//!   never stalls inference.
//! - Faults: a failed or timed-out write closes the port and counts the
//!   frame as lost; while the port is gone (USB adapter unplugged) frames
//!   keep arriving and are dropped and counted; the writer reopens the port
//!   with exponential backoff and carries on when it returns.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Where and how to write.
#[derive(Clone, Debug, PartialEq)]
pub struct SerialConfig {
    pub path: String,
    pub baud_rate: u32,
    pub parity: serialport::Parity,
    pub flow_control: serialport::FlowControl,
    /// A write that takes longer fails (the frame is lost, the port reopened).
    pub write_timeout: Duration,
    /// First and longest wait between reopening attempts.
    pub backoff_min: Duration,
    pub backoff_max: Duration,
}

impl SerialConfig {
    pub const DEFAULT_BAUD: u32 = 921_600;

    pub fn new(path: &str, baud_rate: u32) -> SerialConfig {
        SerialConfig {
            path: path.to_string(),
            baud_rate,
            parity: serialport::Parity::None,
            flow_control: serialport::FlowControl::None,
            write_timeout: Duration::from_millis(200),
            backoff_min: Duration::from_millis(50),
            backoff_max: Duration::from_secs(2),
        }
    }

    /// Parses `serial:PATH[@BAUD][,OPTION...]` (the `serial:` prefix is
    /// optional); options: `none`, `even`, `odd` (parity), `rtscts` or
    /// `xonxoff` (flow control). The error says why, not which spec (the
    /// caller names it).
    pub fn parse(spec: &str) -> Result<SerialConfig, String> {
        let s = spec.strip_prefix("serial:").unwrap_or(spec);
        let mut parts = s.split(',');
        let port = parts.next().unwrap_or_default();
        let (path, baud) = match port.rsplit_once('@') {
            Some((p, b)) => {
                let baud = b
                    .parse::<u32>()
                    .ok()
                    .filter(|&b| b > 0)
                    .ok_or_else(|| format!("baud rate `{b}` is not a positive integer"))?;
                (p, baud)
            }
            None => (port, Self::DEFAULT_BAUD),
        };
        if path.is_empty() {
            return Err("no port path".into());
        }
        let mut config = SerialConfig::new(path, baud);
        for option in parts {
            match option {
                "none" => config.parity = serialport::Parity::None,
                "even" => config.parity = serialport::Parity::Even,
                "odd" => config.parity = serialport::Parity::Odd,
                "rtscts" => config.flow_control = serialport::FlowControl::Hardware,
                "xonxoff" => config.flow_control = serialport::FlowControl::Software,
                other => {
                    return Err(format!(
                        "unknown option `{other}` (none, even, odd, rtscts, xonxoff)"
                    ))
                }
            }
        }
        Ok(config)
    }
}

/// What the sink has done so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SinkStats {
    /// Frames (one camera frame's messages) written completely.
    pub written: u64,
    /// Frames replaced before they were written (latest wins).
    pub replaced: u64,
    /// Frames lost: the port was gone, or a write failed or timed out.
    pub lost: u64,
    /// Successful (re)openings after the first.
    pub reconnects: u64,
    /// Failed opening attempts.
    pub open_failures: u64,
    pub connected: bool,
}

impl SinkStats {
    /// Frames that did not reach the line, for the status message.
    pub fn dropped(&self) -> u64 {
        self.replaced + self.lost
    }
}

/// Bytes reserved for each of the two frame buffers (pending and being
/// written), which swap: a frame of 255 poses is 12.3 kB, so sending never
/// allocates in steady state.
const FRAME_CAPACITY: usize = 16 * 1024;

#[derive(Default)]
struct Slot {
    pending: Vec<u8>,
    has_pending: bool,
    closing: bool,
    stats: SinkStats,
}

struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        // A poisoned lock only means the other side panicked; the data is
        // plain counters and bytes, still usable.
        self.slot.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A serial port fed from a latest-wins slot by a writer thread.
pub struct SerialSink {
    shared: Arc<Shared>,
    writer: Option<JoinHandle<()>>,
}

impl SerialSink {
    /// Starts the writer thread; the port is opened there (and reopened
    /// whenever it fails), so a missing port is not an error here.
    pub fn start(config: SerialConfig) -> SerialSink {
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot {
                pending: Vec::with_capacity(FRAME_CAPACITY),
                ..Slot::default()
            }),
            wake: Condvar::new(),
        });
        let s = Arc::clone(&shared);
        let writer = std::thread::Builder::new()
            .name("istnet-serial".into())
            .spawn(move || writer_loop(&config, &s))
            .ok();
        SerialSink { shared, writer }
    }

    /// Queues one frame's bytes, replacing any not yet written. Never
    /// blocks on the line.
    pub fn send(&self, bytes: &[u8]) {
        let mut slot = self.shared.lock();
        if slot.has_pending {
            slot.stats.replaced += 1;
        }
        slot.pending.clear();
        slot.pending.extend_from_slice(bytes);
        slot.has_pending = true;
        drop(slot);
        self.shared.wake.notify_one();
    }

    pub fn stats(&self) -> SinkStats {
        self.shared.lock().stats
    }

    /// Writes what is pending (one last try) and stops the writer.
    pub fn close(mut self) -> SinkStats {
        self.stop();
        self.stats()
    }

    fn stop(&mut self) {
        self.shared.lock().closing = true;
        self.shared.wake.notify_one();
        if let Some(w) = self.writer.take() {
            // A writer that panicked has nothing left to clean up.
            let _ = w.join();
        }
    }
}

impl Drop for SerialSink {
    fn drop(&mut self) {
        self.stop();
    }
}

fn open(config: &SerialConfig) -> serialport::Result<Box<dyn serialport::SerialPort>> {
    serialport::new(&config.path, config.baud_rate)
        .parity(config.parity)
        .flow_control(config.flow_control)
        .timeout(config.write_timeout)
        .open()
}

fn writer_loop(config: &SerialConfig, shared: &Shared) {
    let mut port: Option<Box<dyn serialport::SerialPort>> = None;
    let mut ever_opened = false;
    let mut backoff = config.backoff_min;
    let mut next_attempt = Instant::now();
    let mut frame = Vec::with_capacity(FRAME_CAPACITY);
    loop {
        // Keep the port open whenever we can, frame or not.
        if port.is_none() && Instant::now() >= next_attempt {
            match open(config) {
                Ok(p) => {
                    port = Some(p);
                    backoff = config.backoff_min;
                    let mut slot = shared.lock();
                    slot.stats.connected = true;
                    if ever_opened {
                        slot.stats.reconnects += 1;
                    }
                    ever_opened = true;
                }
                Err(_) => {
                    shared.lock().stats.open_failures += 1;
                    next_attempt = Instant::now() + backoff;
                    backoff = (backoff * 2).min(config.backoff_max);
                }
            }
        }
        {
            let mut slot = shared.lock();
            if !slot.has_pending && !slot.closing {
                let wait = if port.is_none() {
                    next_attempt.saturating_duration_since(Instant::now())
                } else {
                    Duration::from_millis(100)
                };
                slot = shared
                    .wake
                    .wait_timeout(slot, wait.max(Duration::from_millis(1)))
                    .map(|(g, _)| g)
                    .unwrap_or_else(|e| e.into_inner().0);
            }
            if !slot.has_pending {
                if slot.closing {
                    return;
                }
                continue;
            }
            std::mem::swap(&mut frame, &mut slot.pending);
            slot.has_pending = false;
            if port.is_none() {
                slot.stats.lost += 1;
                if slot.closing {
                    return;
                }
                continue;
            }
        }
        let ok = port
            .as_mut()
            .is_some_and(|p| p.write_all(&frame).and_then(|()| p.flush()).is_ok());
        let mut slot = shared.lock();
        if ok {
            slot.stats.written += 1;
        } else {
            slot.stats.lost += 1;
            slot.stats.connected = false;
            port = None;
            next_attempt = Instant::now() + backoff;
        }
        if slot.closing && !slot.has_pending {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn port_specs_parse() {
        let c = SerialConfig::parse("serial:/dev/ttyUSB0@115200").expect("valid");
        assert_eq!((c.path.as_str(), c.baud_rate), ("/dev/ttyUSB0", 115_200));
        let c = SerialConfig::parse("/dev/ttyACM1").expect("valid");
        assert_eq!((c.path.as_str(), c.baud_rate), ("/dev/ttyACM1", 921_600));
        let e = SerialConfig::parse("serial:/dev/ttyS0@fast").expect_err("bad baud");
        assert!(e.contains("fast"), "{e}");
        assert!(SerialConfig::parse("serial:").is_err());
        let c = SerialConfig::parse("serial:/dev/ttyAMA0@57600,even,rtscts").expect("valid");
        assert_eq!(c.parity, serialport::Parity::Even);
        assert_eq!(c.flow_control, serialport::FlowControl::Hardware);
        let e = SerialConfig::parse("serial:/dev/ttyAMA0,mark").expect_err("bad option");
        assert!(e.contains("mark"), "{e}");
    }

    #[test]
    fn a_missing_port_loses_frames_without_blocking() {
        let mut config = SerialConfig::new("/nonexistent/tty", 115_200);
        config.backoff_min = Duration::from_millis(5);
        let sink = SerialSink::start(config);
        for _ in 0..50 {
            sink.send(&[1, 2, 3, 0]);
        }
        let stats = sink.close();
        assert_eq!(stats.written, 0);
        assert_eq!(stats.replaced + stats.lost, 50, "{stats:?}");
        assert!(stats.open_failures >= 1 && !stats.connected);
    }
}
