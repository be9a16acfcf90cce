//! Pseudo-terminal pairs for the serial tests: a real tty whose master
//! end the test reads while the code under test opens the slave by path.

use std::fs::File;
use std::io::Read;
use std::os::fd::{FromRawFd, OwnedFd};
use std::path::PathBuf;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use istnet_edge::protocol::{DecodeError, Decoder, Message};

/// A pty pair: the master as a file, the slave's device path.
pub struct Pty {
    pub master: File,
    pub slave_path: PathBuf,
}

pub fn open_pty() -> Pty {
    let (mut master, mut slave) = (-1, -1);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: openpty writes two fds and a NUL-terminated name into the
    // buffers we own; the null termios/winsize pointers are allowed.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            name.as_mut_ptr(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(rc, 0, "openpty failed");
    // SAFETY: both fds were just returned by openpty and are owned here.
    let (master, slave) = unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
    // SAFETY: openpty NUL-terminated the name.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) };
    let slave_path = PathBuf::from(path.to_str().expect("utf-8 pty name"));
    drop(slave); // the sink opens it by path
    Pty {
        master: File::from(master),
        slave_path,
    }
}

/// Reads the master end on a thread and sends every decoded outcome. A
/// master read fails (EIO) while no one has the slave open, so failures
/// are retried for a while rather than ending the reader (which would
/// close the master and remove the slave device).
pub fn reader(mut master: File) -> mpsc::Receiver<Result<Message, DecodeError>> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let mut decoder = Decoder::new();
        let mut buf = [0u8; 4096];
        let mut idle_since = Instant::now();
        while idle_since.elapsed() < Duration::from_secs(20) {
            match master.read(&mut buf) {
                Ok(n) if n > 0 => {
                    idle_since = Instant::now();
                    for &b in &buf[..n] {
                        if let Some(r) = decoder.push(b) {
                            if tx.send(r).is_err() {
                                return;
                            }
                        }
                    }
                }
                _ => std::thread::sleep(Duration::from_millis(2)),
            }
        }
    });
    rx
}
