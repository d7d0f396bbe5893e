//! The device side of a serial line for the servo emulator: a pseudo-terminal it creates
//! (`openpty`, raw mode; clients open the slave's path) or a serial device it is given, read with
//! a timeout and written whole. Plain `libc`; the client side (the driver) uses `serialport`.

use std::ffi::CString;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::path::{Path, PathBuf};

/// A serial line failed; every variant names the device.
#[derive(Debug, thiserror::Error)]
pub enum LineError {
    #[error("cannot create a pseudo-terminal")]
    OpenPty(#[source] std::io::Error),
    #[error("{path}: cannot {op}")]
    Device {
        path: PathBuf,
        op: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: the other end hung up")]
    HungUp { path: PathBuf },
}

/// One end of a serial line.
pub struct SerialLine {
    fd: OwnedFd,
    /// The slave of a pseudo-terminal, kept open so that the master never reads EIO while no
    /// client has the line open.
    _slave: Option<OwnedFd>,
    path: PathBuf,
}

fn last_error() -> std::io::Error {
    std::io::Error::last_os_error()
}

/// Raw mode: no echo, no line editing, no translation, 8 data bits.
fn make_raw(fd: i32) -> std::io::Result<()> {
    // SAFETY: termios is plain data filled by tcgetattr before use.
    unsafe {
        let mut t: libc::termios = core::mem::zeroed();
        if libc::tcgetattr(fd, &mut t) != 0 {
            return Err(last_error());
        }
        libc::cfmakeraw(&mut t);
        if libc::tcsetattr(fd, libc::TCSANOW, &t) != 0 {
            return Err(last_error());
        }
    }
    Ok(())
}

impl SerialLine {
    /// A new pseudo-terminal; clients open [`Self::path`].
    pub fn pty() -> Result<Self, LineError> {
        let (mut master, mut slave) = (0i32, 0i32);
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: openpty writes two fds and a NUL-terminated name of at most 128 bytes here.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                name.as_mut_ptr(),
                core::ptr::null(),
                core::ptr::null(),
            )
        };
        if rc != 0 {
            return Err(LineError::OpenPty(last_error()));
        }
        // SAFETY: both fds were just returned to us by openpty and are owned from here on.
        let (master, slave) =
            unsafe { (OwnedFd::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        // SAFETY: `name` is NUL-terminated by openpty.
        let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) };
        let path = PathBuf::from(path.to_string_lossy().into_owned());
        for fd in [master.as_raw_fd(), slave.as_raw_fd()] {
            make_raw(fd).map_err(|source| LineError::Device {
                path: path.clone(),
                op: "set raw mode",
                source,
            })?;
        }
        Ok(Self {
            fd: master,
            _slave: Some(slave),
            path,
        })
    }

    /// A serial device (e.g. `/dev/ttyUSB0`), raw, at `baud`.
    pub fn device(path: &Path, baud: u32) -> Result<Self, LineError> {
        let err = |op| {
            let path = path.to_path_buf();
            move |source| LineError::Device { path, op, source }
        };
        let c = CString::new(path.as_os_str().as_encoded_bytes()).map_err(|_| {
            err("use the path")(std::io::Error::from(std::io::ErrorKind::InvalidInput))
        })?;
        // SAFETY: a NUL-terminated path; the fd is owned from here on.
        let fd = unsafe { libc::open(c.as_ptr(), libc::O_RDWR | libc::O_NOCTTY | libc::O_CLOEXEC) };
        if fd < 0 {
            return Err(err("open")(last_error()));
        }
        // SAFETY: just opened.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        make_raw(fd.as_raw_fd()).map_err(err("set raw mode"))?;
        set_baud(fd.as_raw_fd(), baud).map_err(err("set the baud rate"))?;
        Ok(Self {
            fd,
            _slave: None,
            path: path.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads what is there within `timeout` (0 bytes: nothing came).
    pub fn read(&self, buf: &mut [u8], timeout: std::time::Duration) -> Result<usize, LineError> {
        let mut pfd = libc::pollfd {
            fd: self.fd.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: timeout.as_secs() as libc::time_t,
            tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
        };
        // SAFETY: one pollfd, a valid timespec, no signal mask change.
        let rc = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
        if rc < 0 {
            let e = last_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                return Ok(0);
            }
            return Err(self.device_err("wait for data", e));
        }
        if rc == 0 {
            return Ok(0);
        }
        if pfd.revents & libc::POLLIN == 0 && pfd.revents & (libc::POLLHUP | libc::POLLERR) != 0 {
            return Err(LineError::HungUp {
                path: self.path.clone(),
            });
        }
        // SAFETY: reading into our own buffer.
        let n = unsafe { libc::read(self.fd.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
        if n < 0 {
            let e = last_error();
            if matches!(
                e.kind(),
                std::io::ErrorKind::Interrupted | std::io::ErrorKind::WouldBlock
            ) {
                return Ok(0);
            }
            return Err(self.device_err("read", e));
        }
        Ok(n as usize)
    }

    /// Writes all of `bytes`.
    pub fn write_all(&self, mut bytes: &[u8]) -> Result<(), LineError> {
        while !bytes.is_empty() {
            // SAFETY: writing from our own buffer.
            let n = unsafe { libc::write(self.fd.as_raw_fd(), bytes.as_ptr().cast(), bytes.len()) };
            if n < 0 {
                let e = last_error();
                if e.kind() == std::io::ErrorKind::Interrupted {
                    continue;
                }
                return Err(self.device_err("write", e));
            }
            bytes = &bytes[n as usize..];
        }
        Ok(())
    }

    fn device_err(&self, op: &'static str, source: std::io::Error) -> LineError {
        LineError::Device {
            path: self.path.clone(),
            op,
            source,
        }
    }
}

/// The termios speed of a standard rate (the XL430's rates above 1 Mbaud need the nonstandard
/// speeds of the adapter's driver and are refused here).
fn speed_of(baud: u32) -> Option<libc::speed_t> {
    Some(match baud {
        9_600 => libc::B9600,
        57_600 => libc::B57600,
        115_200 => libc::B115200,
        1_000_000 => libc::B1000000,
        2_000_000 => libc::B2000000,
        3_000_000 => libc::B3000000,
        4_000_000 => libc::B4000000,
        _ => return None,
    })
}

fn set_baud(fd: i32, baud: u32) -> std::io::Result<()> {
    let speed =
        speed_of(baud).ok_or_else(|| std::io::Error::from(std::io::ErrorKind::InvalidInput))?;
    // SAFETY: termios is plain data filled by tcgetattr before use.
    unsafe {
        let mut t: libc::termios = core::mem::zeroed();
        if libc::tcgetattr(fd, &mut t) != 0 {
            return Err(last_error());
        }
        libc::cfsetispeed(&mut t, speed);
        libc::cfsetospeed(&mut t, speed);
        if libc::tcsetattr(fd, libc::TCSANOW, &t) != 0 {
            return Err(last_error());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::time::Duration;

    #[test]
    fn a_pty_carries_bytes_both_ways_and_reads_time_out() {
        let line = SerialLine::pty().unwrap();
        assert!(
            line.path().starts_with("/dev/pts"),
            "{}",
            line.path().display()
        );
        let mut client = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(line.path())
            .unwrap();
        client.write_all(&[0xFF, 0xFF, 0xFD, 0x00, 0x0A]).unwrap();
        let mut buf = [0u8; 16];
        let mut got = Vec::new();
        while got.len() < 5 {
            let n = line.read(&mut buf, Duration::from_secs(1)).unwrap();
            assert!(n > 0, "timed out");
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(
            got,
            [0xFF, 0xFF, 0xFD, 0x00, 0x0A],
            "raw: no translation of 0x0A"
        );
        assert_eq!(
            line.read(&mut buf, Duration::from_millis(10)).unwrap(),
            0,
            "nothing more"
        );
        line.write_all(&[0x55, 0x0D]).unwrap();
        let mut back = [0u8; 2];
        client.read_exact(&mut back).unwrap();
        assert_eq!(back, [0x55, 0x0D]);
    }

    #[test]
    fn a_missing_device_names_its_path() {
        let err = SerialLine::device(Path::new("/nonexistent/ttyUSB9"), 57_600)
            .err()
            .unwrap();
        assert_eq!(err.to_string(), "/nonexistent/ttyUSB9: cannot open");
    }
}
