//! World positions `(frames, points, 3)` and their observation mask `(frames, points)`.

use crate::{Error, Result};
use glam::DVec3;

/// Positions in metres, y up, one flat row-major buffer `[frame][point][xyz]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Positions {
    pub frames: usize,
    pub points: usize,
    pub data: Vec<f64>,
}

impl Positions {
    pub fn zeros(frames: usize, points: usize) -> Self {
        Positions {
            frames,
            points,
            data: vec![0.0; frames * points * 3],
        }
    }

    pub fn from_vec(frames: usize, points: usize, data: Vec<f64>) -> Result<Self> {
        if data.len() != frames * points * 3 {
            return Err(Error::Shape(format!(
                "{} values for {frames} frames x {points} points x 3",
                data.len()
            )));
        }
        Ok(Positions {
            frames,
            points,
            data,
        })
    }

    #[inline]
    pub fn get(&self, frame: usize, point: usize) -> DVec3 {
        let i = (frame * self.points + point) * 3;
        DVec3::new(self.data[i], self.data[i + 1], self.data[i + 2])
    }

    #[inline]
    pub fn set(&mut self, frame: usize, point: usize, p: DVec3) {
        let i = (frame * self.points + point) * 3;
        self.data[i] = p.x;
        self.data[i + 1] = p.y;
        self.data[i + 2] = p.z;
    }

    /// The 3 coordinates of one frame's point.
    #[inline]
    pub fn xyz(&self, frame: usize, point: usize) -> &[f64] {
        let i = (frame * self.points + point) * 3;
        &self.data[i..i + 3]
    }

    /// One frame's points as a flat slice of `points * 3` values.
    #[inline]
    pub fn frame(&self, frame: usize) -> &[f64] {
        let n = self.points * 3;
        &self.data[frame * n..(frame + 1) * n]
    }

    #[inline]
    pub fn frame_mut(&mut self, frame: usize) -> &mut [f64] {
        let n = self.points * 3;
        &mut self.data[frame * n..(frame + 1) * n]
    }

    /// A copy of the frames `start..end`.
    pub fn slice_frames(&self, start: usize, end: usize) -> Positions {
        let n = self.points * 3;
        Positions {
            frames: end - start,
            points: self.points,
            data: self.data[start * n..end * n].to_vec(),
        }
    }
}

/// Which entries are observed: `true` = observed, `false` = missing.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mask {
    pub frames: usize,
    pub points: usize,
    pub data: Vec<bool>,
}

impl Mask {
    pub fn all_observed(frames: usize, points: usize) -> Self {
        Mask {
            frames,
            points,
            data: vec![true; frames * points],
        }
    }

    pub fn from_vec(frames: usize, points: usize, data: Vec<bool>) -> Result<Self> {
        if data.len() != frames * points {
            return Err(Error::Shape(format!(
                "mask of {} values for {frames} frames x {points} points",
                data.len()
            )));
        }
        Ok(Mask {
            frames,
            points,
            data,
        })
    }

    #[inline]
    pub fn observed(&self, frame: usize, point: usize) -> bool {
        self.data[frame * self.points + point]
    }

    #[inline]
    pub fn set(&mut self, frame: usize, point: usize, observed: bool) {
        self.data[frame * self.points + point] = observed;
    }

    pub fn missing_count(&self) -> usize {
        self.data.iter().filter(|o| !**o).count()
    }

    /// Maximal runs of missing frames of one point, as `(first, last)` inclusive.
    pub fn gaps(&self, point: usize) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        let mut start = None;
        for f in 0..self.frames {
            match (self.observed(f, point), start) {
                (false, None) => start = Some(f),
                (true, Some(s)) => {
                    out.push((s, f - 1));
                    start = None;
                }
                _ => {}
            }
        }
        if let Some(s) = start {
            out.push((s, self.frames - 1));
        }
        out
    }

    /// Per `(frame, point)`, row-major like `data`: how many frames away the nearest frame
    /// is where the point is observed (0 where it is observed; `usize::MAX` for a point never
    /// observed).
    pub fn frames_to_observed(&self) -> Vec<usize> {
        let (t, n) = (self.frames, self.points);
        let mut out = vec![usize::MAX; t * n];
        for p in 0..n {
            let mut last = None;
            for f in 0..t {
                if self.observed(f, p) {
                    last = Some(f);
                }
                if let Some(l) = last {
                    out[f * n + p] = f - l;
                }
            }
            let mut next = None;
            for f in (0..t).rev() {
                if self.observed(f, p) {
                    next = Some(f);
                }
                if let Some(x) = next {
                    out[f * n + p] = out[f * n + p].min(x - f);
                }
            }
        }
        out
    }

    /// Same shape as `positions`, or an error saying how they differ.
    pub fn check_shape(&self, positions: &Positions) -> Result<()> {
        if self.frames != positions.frames || self.points != positions.points {
            return Err(Error::Shape(format!(
                "mask is {} x {}, positions are {} x {}",
                self.frames, self.points, positions.frames, positions.points
            )));
        }
        Ok(())
    }
}

/// The points that `mask` observes in some frame, in order, with `positions` and `mask` cut
/// down to those points (for fills that cannot place a point never seen).
pub fn seen_points(positions: &Positions, mask: &Mask) -> (Vec<usize>, Positions, Mask) {
    let frames = positions.frames;
    let seen: Vec<usize> = (0..positions.points)
        .filter(|p| (0..frames).any(|f| mask.observed(f, *p)))
        .collect();
    let mut sub = Positions::zeros(frames, seen.len());
    let mut sub_mask = Mask::all_observed(frames, seen.len());
    for f in 0..frames {
        for (q, p) in seen.iter().enumerate() {
            sub.set(f, q, positions.get(f, *p));
            sub_mask.set(f, q, mask.observed(f, *p));
        }
    }
    (seen, sub, sub_mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_to_observed_counts_to_the_nearer_side() {
        // Point 0: observed at frames 0 and 6; point 1: never.
        let mut m = Mask::all_observed(8, 2);
        for f in 0..8 {
            m.set(f, 0, f == 0 || f == 6);
            m.set(f, 1, false);
        }
        let d = m.frames_to_observed();
        let p0: Vec<usize> = (0..8).map(|f| d[f * 2]).collect();
        assert_eq!(p0, [0, 1, 2, 3, 2, 1, 0, 1]);
        assert!((0..8).all(|f| d[f * 2 + 1] == usize::MAX));
    }
}
