//! Recorded camera streams: `hvs capture --record FILE` writes every published frame, `hvs capture
//! --replay FILE` publishes them again (DESIGN.md "Capture sources"). A replayed stream gives the
//! estimators the very pixels and poses they saw live, so a run's perception can be re-run
//! offline and compared frame by frame.
//!
//! File layout (little-endian): a 24-byte header `b"HVSFRAME"`, format version `u32` (1), width
//! and height in pixels (`u32` each), 4 reserved bytes (0); then one record per frame: sequence
//! number `u64`, capture time `u64` (ns, the recording process's monotonic clock), tendon
//! configuration `[f64; 2]` (mm), then width x height x 3 bytes of RGB.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"HVSFRAME";
const VERSION: u32 = 1;
const HEADER_BYTES: u64 = 24;
/// seq, t_capture_ns, q_mm[2].
const RECORD_HEADER_BYTES: usize = 32;

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("{}: cannot read or write the recording", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {field} = {value}: {requirement}", path.display())]
    Header {
        path: PathBuf,
        field: &'static str,
        value: String,
        requirement: String,
    },
    #[error("{}: frame {index}: {field} = {value}: {requirement}", path.display())]
    Record {
        path: PathBuf,
        index: u64,
        field: &'static str,
        value: String,
        requirement: String,
    },
}

/// One recorded frame's header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedFrame {
    pub seq: u64,
    pub t_capture_ns: u64,
    pub q_mm: [f64; 2],
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReplayError + '_ {
    move |source| ReplayError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Appends frames to a recording.
pub struct FrameRecorder {
    path: PathBuf,
    out: BufWriter<File>,
    frame_bytes: usize,
    frames: u64,
}

impl FrameRecorder {
    /// Creates (truncates) `path` for frames of `width_px` x `height_px`.
    pub fn create(path: &Path, width_px: u32, height_px: u32) -> Result<Self, ReplayError> {
        let file = File::create(path).map_err(io(path))?;
        let mut out = BufWriter::new(file);
        let mut header = Vec::with_capacity(HEADER_BYTES as usize);
        header.extend_from_slice(MAGIC);
        header.extend_from_slice(&VERSION.to_le_bytes());
        header.extend_from_slice(&width_px.to_le_bytes());
        header.extend_from_slice(&height_px.to_le_bytes());
        header.extend_from_slice(&[0; 4]);
        out.write_all(&header).map_err(io(path))?;
        Ok(Self {
            path: path.to_path_buf(),
            out,
            frame_bytes: width_px as usize * height_px as usize * 3,
            frames: 0,
        })
    }

    /// Appends one frame (`rgb` must hold exactly width x height x 3 bytes).
    pub fn append(&mut self, frame: &RecordedFrame, rgb: &[u8]) -> Result<(), ReplayError> {
        if rgb.len() != self.frame_bytes {
            return Err(ReplayError::Record {
                path: self.path.clone(),
                index: self.frames,
                field: "pixels",
                value: format!("{} bytes", rgb.len()),
                requirement: format!("{} bytes (width x height x 3)", self.frame_bytes),
            });
        }
        let mut head = [0u8; RECORD_HEADER_BYTES];
        head[0..8].copy_from_slice(&frame.seq.to_le_bytes());
        head[8..16].copy_from_slice(&frame.t_capture_ns.to_le_bytes());
        head[16..24].copy_from_slice(&frame.q_mm[0].to_le_bytes());
        head[24..32].copy_from_slice(&frame.q_mm[1].to_le_bytes());
        self.out.write_all(&head).map_err(io(&self.path))?;
        self.out.write_all(rgb).map_err(io(&self.path))?;
        self.frames += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Flushes to disk (also done, errors ignored, on drop).
    pub fn finish(mut self) -> Result<u64, ReplayError> {
        self.out.flush().map_err(io(&self.path))?;
        Ok(self.frames)
    }
}

/// Reads a recording frame by frame, checking every field before it is handed on.
pub struct FrameReplay {
    path: PathBuf,
    input: BufReader<File>,
    pub width_px: u32,
    pub height_px: u32,
    frames: u64,
    next: u64,
    last_seq: Option<u64>,
    cut: Option<ReplayError>,
}

impl FrameReplay {
    /// Opens `path` and checks its header. A file that ends inside a frame (a recording cut
    /// short) replays its whole frames; [`Self::cut`] reports the cut one.
    pub fn open(path: &Path) -> Result<Self, ReplayError> {
        let header_err =
            |field: &'static str, value: String, requirement: String| ReplayError::Header {
                path: path.to_path_buf(),
                field,
                value,
                requirement,
            };
        let mut file = File::open(path).map_err(io(path))?;
        let len = file.seek(SeekFrom::End(0)).map_err(io(path))?;
        file.seek(SeekFrom::Start(0)).map_err(io(path))?;
        if len < HEADER_BYTES {
            return Err(header_err(
                "length",
                format!("{len} bytes"),
                format!("at least the {HEADER_BYTES}-byte header"),
            ));
        }
        let mut input = BufReader::new(file);
        let mut h = [0u8; HEADER_BYTES as usize];
        input.read_exact(&mut h).map_err(io(path))?;
        if &h[0..8] != MAGIC {
            return Err(header_err(
                "magic",
                format!("{:?}", String::from_utf8_lossy(&h[0..8])),
                "\"HVSFRAME\" (not an hvs frame recording)".into(),
            ));
        }
        let word = |i: usize| u32::from_le_bytes([h[i], h[i + 1], h[i + 2], h[i + 3]]);
        let (version, width_px, height_px) = (word(8), word(12), word(16));
        if version != VERSION {
            return Err(header_err(
                "version",
                version.to_string(),
                format!("{VERSION}"),
            ));
        }
        let frame_bytes = width_px as u64 * height_px as u64 * 3;
        if frame_bytes == 0 || frame_bytes > crate::runtime::ports::FRAME_CAPACITY_BYTES as u64 {
            return Err(header_err(
                "width x height",
                format!("{width_px} x {height_px}"),
                format!(
                    "non-empty, at most {} pixels",
                    crate::runtime::ports::FRAME_CAPACITY_BYTES / 3
                ),
            ));
        }
        let record = RECORD_HEADER_BYTES as u64 + frame_bytes;
        let body = len - HEADER_BYTES;
        let cut = (!body.is_multiple_of(record)).then(|| ReplayError::Record {
            path: path.to_path_buf(),
            index: body / record,
            field: "length",
            value: format!("{} bytes", body % record),
            requirement: format!("a whole frame of {record} bytes (file truncated?)"),
        });
        Ok(Self {
            cut,
            path: path.to_path_buf(),
            input,
            width_px,
            height_px,
            frames: body / record,
            next: 0,
            last_seq: None,
        })
    }

    /// Whole frames in the file.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The frame the file ends in, cut short (not replayed), if it does.
    pub fn cut(&self) -> Option<&ReplayError> {
        self.cut.as_ref()
    }

    /// Bytes of RGB per frame.
    pub fn frame_bytes(&self) -> usize {
        self.width_px as usize * self.height_px as usize * 3
    }

    /// Reads the next frame's pixels into `rgb` (exactly [`Self::frame_bytes`] long) and returns
    /// its header; `None` after the last frame. A record with a non-finite pose or a sequence
    /// number that does not increase is an error, and `rgb` is then not to be used.
    pub fn next_into(&mut self, rgb: &mut [u8]) -> Result<Option<RecordedFrame>, ReplayError> {
        if self.next >= self.frames {
            return Ok(None);
        }
        let index = self.next;
        let rec_err =
            |field: &'static str, value: String, requirement: String| ReplayError::Record {
                path: self.path.clone(),
                index,
                field,
                value,
                requirement,
            };
        if rgb.len() != self.frame_bytes() {
            return Err(rec_err(
                "destination",
                format!("{} bytes", rgb.len()),
                format!("{} bytes", self.frame_bytes()),
            ));
        }
        let mut head = [0u8; RECORD_HEADER_BYTES];
        self.input.read_exact(&mut head).map_err(io(&self.path))?;
        self.input.read_exact(rgb).map_err(io(&self.path))?;
        self.next += 1;
        let u = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&head[i..i + 8]);
            b
        };
        let frame = RecordedFrame {
            seq: u64::from_le_bytes(u(0)),
            t_capture_ns: u64::from_le_bytes(u(8)),
            q_mm: [f64::from_le_bytes(u(16)), f64::from_le_bytes(u(24))],
        };
        for (k, v) in frame.q_mm.iter().enumerate() {
            if !v.is_finite() {
                let field = if k == 0 { "q_mm[0]" } else { "q_mm[1]" };
                return Err(rec_err(field, v.to_string(), "finite".into()));
            }
        }
        if self.last_seq.is_some_and(|s| frame.seq <= s) {
            return Err(rec_err(
                "seq",
                frame.seq.to_string(),
                format!(
                    "greater than the previous frame's {}",
                    self.last_seq.unwrap_or(0)
                ),
            ));
        }
        self.last_seq = Some(frame.seq);
        Ok(Some(frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixels(k: u8, n: usize) -> Vec<u8> {
        (0..n)
            .map(|i| (i as u8).wrapping_mul(7).wrapping_add(k))
            .collect()
    }

    fn record(path: &Path, frames: &[RecordedFrame]) {
        let mut r = FrameRecorder::create(path, 4, 3).unwrap();
        for (k, f) in frames.iter().enumerate() {
            r.append(f, &pixels(k as u8, 36)).unwrap();
        }
        assert_eq!(r.finish().unwrap(), frames.len() as u64);
    }

    fn frame(seq: u64, q0: f64) -> RecordedFrame {
        RecordedFrame {
            seq,
            t_capture_ns: 1_000 * seq,
            q_mm: [q0, -1.5],
        }
    }

    #[test]
    fn frames_come_back_bit_identical_then_none() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.hvsframes");
        let frames = [frame(3, 0.25), frame(4, 0.5), frame(9, -7.0)];
        record(&path, &frames);
        let mut r = FrameReplay::open(&path).unwrap();
        assert_eq!((r.width_px, r.height_px, r.frames()), (4, 3, 3));
        let mut rgb = vec![0u8; r.frame_bytes()];
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(r.next_into(&mut rgb).unwrap(), Some(*f));
            assert_eq!(rgb, pixels(k as u8, 36));
        }
        assert_eq!(r.next_into(&mut rgb).unwrap(), None);
    }

    #[test]
    fn bad_files_name_the_file_field_and_value() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.hvsframes");
        record(&path, &[frame(1, 0.0), frame(2, 0.0)]);
        let bytes = std::fs::read(&path).unwrap();

        // Truncated in the second frame: the first replays, the second is reported.
        std::fs::write(&path, &bytes[..bytes.len() - 5]).unwrap();
        let mut r = FrameReplay::open(&path).unwrap();
        let e = r.cut().unwrap().to_string();
        assert!(
            e.contains("b.hvsframes") && e.contains("frame 1") && e.contains("truncated"),
            "{e}"
        );
        let mut rgb = vec![0u8; r.frame_bytes()];
        assert_eq!(r.next_into(&mut rgb).unwrap(), Some(frame(1, 0.0)));
        assert_eq!(r.next_into(&mut rgb).unwrap(), None);

        // Not a recording.
        let mut other = bytes.clone();
        other[0..8].copy_from_slice(b"PNG\r\n\x1a\n\0");
        std::fs::write(&path, &other).unwrap();
        let e = FrameReplay::open(&path).err().unwrap().to_string();
        assert!(e.contains("magic"), "{e}");

        // Larger than a frame slot.
        let mut big = bytes.clone();
        big[12..16].copy_from_slice(&100_000u32.to_le_bytes());
        std::fs::write(&path, &big).unwrap();
        let e = FrameReplay::open(&path).err().unwrap().to_string();
        assert!(e.contains("width x height = 100000 x 3"), "{e}");

        // A NaN pose in the second frame: the first is delivered, the second refused.
        let mut nan = bytes.clone();
        let second = HEADER_BYTES as usize + RECORD_HEADER_BYTES + 36;
        nan[second + 16..second + 24].copy_from_slice(&f64::NAN.to_le_bytes());
        std::fs::write(&path, &nan).unwrap();
        let mut r = FrameReplay::open(&path).unwrap();
        let mut rgb = vec![0u8; 36];
        assert!(r.next_into(&mut rgb).unwrap().is_some());
        let e = r.next_into(&mut rgb).err().unwrap().to_string();
        assert!(e.contains("frame 1: q_mm[0] = NaN"), "{e}");

        // Sequence numbers must increase.
        record(&path, &[frame(5, 0.0), frame(5, 0.0)]);
        let mut r = FrameReplay::open(&path).unwrap();
        assert!(r.next_into(&mut rgb).unwrap().is_some());
        let e = r.next_into(&mut rgb).err().unwrap().to_string();
        assert!(e.contains("frame 1: seq = 5"), "{e}");

        // The recorder refuses a wrongly sized frame.
        let mut w = FrameRecorder::create(&path, 4, 3).unwrap();
        let e = w
            .append(&frame(1, 0.0), &[0u8; 35])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("frame 0: pixels = 35 bytes"), "{e}");
    }
}
