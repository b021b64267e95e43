//! Episode GIFs: raw RGB frames of several envs tiled into a grid, encoded with the
//! pure-Rust `gif` crate (one NeuQuant palette per frame), looping forever.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::ReportError;

/// File name of the episode GIF inside the report directory.
pub const GIF_NAME: &str = "episode.gif";

/// Hundredths of a second per frame: 20 frames/s, every task's 20 Hz control rate (real time).
pub const FRAME_DELAY_CS: u16 = 5;

/// The base checkpoint a video acts with: `preferred` ("best" or "latest") when complete,
/// else the other one. `None` when the run has neither.
pub fn pick_checkpoint(run_root: &Path, preferred: &str) -> Option<(String, PathBuf)> {
    let other = if preferred == "latest" { "best" } else { "latest" };
    [preferred, other].into_iter().find_map(|name| {
        let dir = run_root.join(bigrasp_store::RunDir::CHECKPOINTS).join(name);
        dir.join(bigrasp_store::CHECKPOINT_MANIFEST).is_file().then(|| (name.to_string(), dir))
    })
}

/// Columns and rows of the grid `num_envs` tiles go in (as square as possible).
pub fn grid(num_envs: u32) -> (u32, u32) {
    let n = num_envs.max(1);
    let cols = (1..=n).find(|c| c * c >= n).unwrap_or(n);
    (cols, n.div_ceil(cols))
}

/// Write `frames` (each `num_envs` images of `size` x `size` RGB, env-major: the bytes
/// of an (N, H, W, 3) uint8 array) as a looping GIF, every frame shown `delay_cs`
/// hundredths of a second. Tiles of a grid without env fill grey. Returns the GIF's
/// (width, height).
pub fn write_gif(
    path: &Path,
    frames: &[Vec<u8>],
    num_envs: u32,
    size: u32,
    delay_cs: u16,
) -> Result<(u32, u32), ReportError> {
    let bad = |message: String| ReportError::Video { path: path.to_path_buf(), message };
    if frames.is_empty() {
        return Err(bad("the kernels returned no frames".into()));
    }
    if num_envs == 0 || size == 0 {
        return Err(bad(format!("need at least one env and a positive size, got {num_envs} envs of {size} px")));
    }
    let (cols, rows) = grid(num_envs);
    let (width, height) = (cols * size, rows * size);
    let (w16, h16) = match (u16::try_from(width), u16::try_from(height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => return Err(bad(format!("{width}x{height} is larger than a GIF allows (65535)"))),
    };
    let tile = (size * size * 3) as usize;
    let expected = tile * num_envs as usize;
    let file = File::create(path).map_err(|source| ReportError::Io { path: path.to_path_buf(), source })?;
    let mut encoder = gif::Encoder::new(BufWriter::new(file), w16, h16, &[]).map_err(|e| bad(e.to_string()))?;
    encoder.set_repeat(gif::Repeat::Infinite).map_err(|e| bad(e.to_string()))?;
    let row_bytes = (width * 3) as usize;
    let side = size as usize;
    for (t, frame) in frames.iter().enumerate() {
        if frame.len() != expected {
            return Err(bad(format!(
                "frame {t} has {} bytes, expected {num_envs} x {size} x {size} x 3 = {expected}",
                frame.len()
            )));
        }
        let mut canvas = vec![128u8; row_bytes * height as usize];
        for (env, image) in frame.chunks_exact(tile).enumerate() {
            let (col, row) = (env % cols as usize, env / cols as usize);
            for (y, line) in image.chunks_exact(side * 3).enumerate() {
                let start = (row * side + y) * row_bytes + col * side * 3;
                canvas[start..start + side * 3].copy_from_slice(line);
            }
        }
        let mut out = gif::Frame::from_rgb_speed(w16, h16, &canvas, 10);
        out.delay = delay_cs;
        encoder.write_frame(&out).map_err(|e| bad(e.to_string()))?;
    }
    Ok((width, height))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_is_square_enough() {
        assert_eq!(grid(1), (1, 1));
        assert_eq!(grid(2), (2, 1));
        assert_eq!(grid(4), (2, 2));
        assert_eq!(grid(5), (3, 2));
        assert_eq!(grid(9), (3, 3));
    }

    #[test]
    fn gif_has_header_size_and_frames() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.gif");
        let (n, size) = (3u32, 8u32);
        let frames: Vec<Vec<u8>> = (0..4u8).map(|t| vec![t * 60; (n * size * size * 3) as usize]).collect();
        let (w, h) = write_gif(&path, &frames, n, size, 5).unwrap();
        assert_eq!((w, h), (16, 16));
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"GIF89a"));
        assert_eq!(u16::from_le_bytes([bytes[6], bytes[7]]), 16);
        assert_eq!(u16::from_le_bytes([bytes[8], bytes[9]]), 16);
        let mut decoder = gif::DecodeOptions::new().read_info(std::fs::File::open(&path).unwrap()).unwrap();
        let mut count = 0;
        while decoder.read_next_frame().unwrap().is_some() {
            count += 1;
        }
        assert_eq!(count, 4);
    }

    #[test]
    fn wrong_frame_length_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.gif");
        let err = write_gif(&path, &[vec![0; 10]], 1, 4, 5).unwrap_err().to_string();
        assert!(err.contains("e.gif") && err.contains("frame 0"), "{err}");
        assert!(write_gif(&path, &[], 1, 4, 5).is_err());
    }
}
