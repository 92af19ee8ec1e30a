//! Skeletons (joint hierarchy, rest offsets, channel layout, rest orientations) and clips.
//!
//! One representation serves both ASF and BVH. A [`Joint`] has an origin placed at `offset`
//! from its parent's origin (in the parent's rest frame), a rest orientation `axis` (ASF's
//! `axis`; identity for BVH), and channels. Its local rotation is
//! `axis * R(channels) * axis⁻¹`, and its world rotation the parent's times that.
//!
//! ASF bones are joints whose origin is the bone's start (the parent bone's end) and whose
//! `end` is the bone vector (`direction * length`); BVH joints have an `end` only for End Sites.
//! The *points* of a skeleton ([`Skeleton::points`]) are what mab measures: for ASF the root
//! and every bone's end (the order of PROTOCOL.md for CMU skeletons); for BVH every joint
//! origin and every End Site.

use crate::{Error, Result};
use glam::{DQuat, DVec3};

#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub fn unit(self) -> DVec3 {
        match self {
            Axis::X => DVec3::X,
            Axis::Y => DVec3::Y,
            Axis::Z => DVec3::Z,
        }
    }

    pub fn letter(self) -> char {
        match self {
            Axis::X => 'X',
            Axis::Y => 'Y',
            Axis::Z => 'Z',
        }
    }
}

/// One animated value of a joint.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Channel {
    Translation(Axis),
    Rotation(Axis),
}

impl Channel {
    /// The BVH name (`Xposition`, `Zrotation`, ...).
    pub fn bvh_name(self) -> &'static str {
        match self {
            Channel::Translation(Axis::X) => "Xposition",
            Channel::Translation(Axis::Y) => "Yposition",
            Channel::Translation(Axis::Z) => "Zposition",
            Channel::Rotation(Axis::X) => "Xrotation",
            Channel::Rotation(Axis::Y) => "Yrotation",
            Channel::Rotation(Axis::Z) => "Zrotation",
        }
    }
}

/// Where a skeleton came from; it decides how rotation channels compose (see
/// [`Skeleton::rotation_listed_outer_first`]).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum SourceFormat {
    Asf,
    Bvh,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    pub name: String,
    pub parent: Option<usize>,
    /// Origin relative to the parent's origin, in the parent's rest frame, file units.
    pub offset: DVec3,
    /// Rest orientation `C`: the local rotation is `C * R(channels) * C⁻¹`.
    pub axis: DQuat,
    /// Channels in the order the motion file stores them.
    pub channels: Vec<Channel>,
    /// ASF: the bone vector (`direction * length`); BVH: the End Site offset. File units, in
    /// this joint's own frame.
    pub end: Option<DVec3>,
}

impl Joint {
    /// This joint's origin in its parent's rest frame for one frame, given the frame's values
    /// of this joint's channels (`values[k]` belongs to `channels[k]`).
    ///
    /// Translation channels *replace* the matching component of `offset` rather than add to
    /// it. That is the common reading of BVH (Blender's and MotionBuilder's importers): the
    /// Bandai Namco files give every joint six channels and store the OFFSET itself in each
    /// frame's position channels, so adding would double every bone. It is also ASF/AMC's: the
    /// AMC root translation is the root's position, not a displacement from `:root position`.
    /// Axes without a translation channel keep `offset`.
    pub fn local_origin(&self, values: &[f64]) -> DVec3 {
        let mut origin = self.offset;
        for (channel, v) in self.channels.iter().zip(values) {
            if let Channel::Translation(axis) = channel {
                match axis {
                    Axis::X => origin.x = *v,
                    Axis::Y => origin.y = *v,
                    Axis::Z => origin.z = *v,
                }
            }
        }
        origin
    }
}

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum PointKind {
    /// The joint's origin.
    Origin,
    /// The joint's `end` (ASF bone end, BVH End Site).
    End,
}

/// A measured point of the skeleton: one joint's origin or end.
#[derive(Clone, Debug, PartialEq)]
pub struct Point {
    pub name: String,
    pub joint: usize,
    pub kind: PointKind,
    /// Index of the parent point (`None` for the root).
    pub parent: Option<usize>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Skeleton {
    pub name: String,
    /// Joints in file order; a parent always comes before its children.
    pub joints: Vec<Joint>,
    /// Metres per file length unit.
    pub metres_per_unit: f64,
    /// Rotation channels hold degrees (`true`) or radians.
    pub angles_in_degrees: bool,
    pub source: SourceFormat,
}

impl Skeleton {
    /// How rotation channels compose. BVH: the first listed rotation is the outermost factor
    /// (`Zrotation Xrotation Yrotation` = `Rz·Rx·Ry`). ASF/AMC: the first listed is applied
    /// first, i.e. innermost (`rx ry rz` = `Rz·Ry·Rx`).
    pub fn rotation_listed_outer_first(&self) -> bool {
        self.source == SourceFormat::Bvh
    }

    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Total number of channels in one frame.
    pub fn channel_count(&self) -> usize {
        self.joints.iter().map(|j| j.channels.len()).sum()
    }

    /// Index of each joint's first channel inside a frame.
    pub fn channel_offsets(&self) -> Vec<usize> {
        let mut out = Vec::with_capacity(self.joints.len());
        let mut at = 0;
        for j in &self.joints {
            out.push(at);
            at += j.channels.len();
        }
        out
    }

    /// The points mab measures (see the module docs), each with its parent point.
    pub fn points(&self) -> Vec<Point> {
        let mut out: Vec<Point> = Vec::new();
        // For each joint, the point that its children hang from.
        let mut attach: Vec<Option<usize>> = vec![None; self.joints.len()];
        match self.source {
            SourceFormat::Asf => {
                for (i, j) in self.joints.iter().enumerate() {
                    let parent = j.parent.and_then(|p| attach[p]);
                    let kind = if j.parent.is_none() || j.end.is_none() {
                        PointKind::Origin
                    } else {
                        PointKind::End
                    };
                    attach[i] = Some(out.len());
                    out.push(Point {
                        name: j.name.clone(),
                        joint: i,
                        kind,
                        parent,
                    });
                }
            }
            SourceFormat::Bvh => {
                for (i, j) in self.joints.iter().enumerate() {
                    let parent = j.parent.and_then(|p| attach[p]);
                    attach[i] = Some(out.len());
                    out.push(Point {
                        name: j.name.clone(),
                        joint: i,
                        kind: PointKind::Origin,
                        parent,
                    });
                    if j.end.is_some() {
                        out.push(Point {
                            name: format!("{}_end", j.name),
                            joint: i,
                            kind: PointKind::End,
                            parent: attach[i],
                        });
                    }
                }
            }
        }
        out
    }

    /// Checks the invariants every reader must produce: parents before children, at most one
    /// root, known channel counts.
    pub fn validate(&self) -> Result<()> {
        if self.joints.is_empty() {
            return Err(Error::Invalid(format!(
                "skeleton {:?} has no joints",
                self.name
            )));
        }
        for (i, j) in self.joints.iter().enumerate() {
            match j.parent {
                None if i != 0 => {
                    return Err(Error::Invalid(format!(
                        "joint {:?} has no parent but is not the first joint",
                        j.name
                    )))
                }
                Some(p) if p >= i => {
                    return Err(Error::Invalid(format!(
                        "joint {:?} comes before its parent",
                        j.name
                    )))
                }
                _ => {}
            }
        }
        if self.joints[0].parent.is_some() {
            return Err(Error::Invalid("the first joint must be the root".into()));
        }
        if !(self.metres_per_unit.is_finite() && self.metres_per_unit > 0.0) {
            return Err(Error::Invalid(format!(
                "metres per unit must be positive, not {}",
                self.metres_per_unit
            )));
        }
        Ok(())
    }
}

/// Motion: `frames × channels` values in the skeleton's channel layout, as the file stores
/// them (degrees or radians per [`Skeleton::angles_in_degrees`], file length units).
#[derive(Clone, Debug, PartialEq)]
pub struct Clip {
    pub frames: usize,
    pub channels: usize,
    /// Frames per second.
    pub fps: f64,
    pub data: Vec<f64>,
}

impl Clip {
    pub fn new(channels: usize, fps: f64) -> Self {
        Clip {
            frames: 0,
            channels,
            fps,
            data: Vec::new(),
        }
    }

    #[inline]
    pub fn frame(&self, f: usize) -> &[f64] {
        &self.data[f * self.channels..(f + 1) * self.channels]
    }

    #[inline]
    pub fn frame_mut(&mut self, f: usize) -> &mut [f64] {
        &mut self.data[f * self.channels..(f + 1) * self.channels]
    }

    pub fn push_frame(&mut self, values: &[f64]) {
        debug_assert_eq!(values.len(), self.channels);
        self.data.extend_from_slice(values);
        self.frames += 1;
    }

    /// Frames whose every value is exactly zero (nothing captured yet, as at the start of
    /// CMU 09_10). PROTOCOL.md drops them before masking.
    pub fn is_blank_frame(&self, f: usize) -> bool {
        self.frame(f).iter().all(|v| *v == 0.0)
    }

    /// A copy without the blank frames.
    pub fn without_blank_frames(&self) -> Clip {
        let mut out = Clip::new(self.channels, self.fps);
        for f in 0..self.frames {
            if !self.is_blank_frame(f) {
                out.push_frame(self.frame(f));
            }
        }
        out
    }
}
