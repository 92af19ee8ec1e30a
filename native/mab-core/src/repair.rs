//! The repair of a take, front to back: which joints the filler works on and how the rig's
//! points map onto them ([`joint_map`]), then mab-motion's repair with the filler's fill
//! ([`Repair`]). `mab repair` reads and writes the take's files around it; the C ABI's
//! `mab_repair` reads the caller's arrays and hands out the repaired frames.

use crate::fill::Filler;
use crate::{Error, Result};
use mab_model::infer::LoadedModel;
use mab_motion::fill::FillOptions;
use mab_motion::kinematics::{Pose, PoseSource};
use mab_motion::repair::{self as rep, JointMap, RepairOptions, RepairOutcome, RepairReport};
use mab_motion::{Mask, Positions, Skeleton};

/// The filler's joints, names and parents: the model's, or CMU's 31 without a model (the
/// joints of the default model).
pub fn filler_joints(model: Option<&LoadedModel>) -> (Vec<String>, Vec<Option<usize>>) {
    match model {
        Some(m) => (m.joints.clone(), m.parents.clone()),
        None => rep::cmu_model_joints(),
    }
}

/// The built-in rules' map of the rig's points onto the joints `names` with `parents`
/// (`mab_motion::repair::map_joints`); one that maps nothing is [`Error::NothingMapped`].
pub fn builtin_map(
    skel: &Skeleton,
    names: &[String],
    parents: &[Option<usize>],
) -> Result<JointMap> {
    let m = rep::map_joints(skel, names, parents)?;
    if m.mapped() == 0 {
        return Err(Error::NothingMapped {
            joints: names.len(),
        });
    }
    Ok(m)
}

/// How the rig's points map onto the filler's joints. The network's joints are its model's,
/// placed by `map` (for each model joint the rig point that is that joint, or -1) or, without
/// one, by the built-in rules; a classical filler works on the rig's own points, or with a
/// `map` on CMU's 31 joints placed by it.
pub fn joint_map(skel: &Skeleton, filler: &Filler, map: Option<&[i32]>) -> Result<JointMap> {
    let (names, parents) = match (filler.model(), map) {
        (Some(model), _) => filler_joints(Some(model)),
        (None, Some(_)) => filler_joints(None),
        (None, None) => return Ok(rep::map_identity(skel)?),
    };
    let Some(map) = map else {
        return builtin_map(skel, &names, &parents);
    };
    if map.len() != names.len() {
        return Err(Error::Shape(format!(
            "joint_map has {} entries; the model has {} joints",
            map.len(),
            names.len()
        )));
    }
    let points = skel.points().len();
    let mut indices = Vec::with_capacity(map.len());
    for (m, p) in map.iter().enumerate() {
        indices.push(match *p {
            -1 => None,
            p if p >= 0 && (p as usize) < points => Some(p as usize),
            p => {
                return Err(Error::UnknownJoint(format!(
                    "joint_map[{m}] ({}) is {p}; the rig has points 0..{points} (-1 = none)",
                    names[m]
                )))
            }
        });
    }
    if indices.iter().all(Option::is_none) {
        return Err(Error::UnknownJoint(
            "joint_map maps none of the filler's joints onto the rig (every entry -1)".into(),
        ));
    }
    Ok(rep::map_from_indices(skel, &indices, &names, &parents)?)
}

/// A repair made ready: the filler, the joint map and the options.
pub struct Repair<'f> {
    pub filler: &'f Filler,
    pub map: JointMap,
    pub options: RepairOptions,
    /// The take's frame rate (the network resamples to its own).
    pub fps: f64,
}

impl<'f> Repair<'f> {
    /// The repair of takes on `skel` by `filler`, its joints mapped by [`joint_map`].
    pub fn new(
        skel: &Skeleton,
        filler: &'f Filler,
        map: Option<&[i32]>,
        options: RepairOptions,
        fps: f64,
    ) -> Result<Repair<'f>> {
        Ok(Repair {
            map: joint_map(skel, filler, map)?,
            filler,
            options,
            fps,
        })
    }

    /// Repairs `poses` where `trusted` (`(frames, rig joints)`, `true` = keep) is false, as
    /// `mab_motion::repair::repair_with`: `out` receives every frame that can differ from its
    /// input, in order. A failure of the filler is returned as the filler gave it.
    pub fn run_with<P: PoseSource + ?Sized>(
        &self,
        skel: &Skeleton,
        poses: &P,
        trusted: &Mask,
        out: &mut dyn FnMut(usize, Pose) -> mab_motion::Result<()>,
    ) -> Result<RepairReport> {
        let opts = FillOptions {
            max_gap: 0,
            parents: Some(self.map.parents.clone()),
        };
        let mut failed: Option<Error> = None;
        let mut fill = |p: &Positions, m: &Mask| {
            self.filler.fill(p, m, &opts, self.fps).map_err(|e| {
                let wrapped = mab_motion::Error::Invalid(e.to_string());
                failed = Some(e);
                wrapped
            })
        };
        let result = rep::repair_with(
            skel,
            poses,
            trusted,
            &self.map,
            &self.options,
            &mut fill,
            out,
        );
        match (result, failed) {
            (Ok(report), _) => Ok(report),
            (Err(_), Some(e)) => Err(e),
            (Err(e), None) => Err(e.into()),
        }
    }

    /// [`Repair::run_with`] over poses in memory, the repaired poses collected.
    pub fn run(&self, skel: &Skeleton, poses: &[Pose], trusted: &Mask) -> Result<RepairOutcome> {
        let mut repaired = poses.to_vec();
        let report = self.run_with(skel, poses, trusted, &mut |f, pose| {
            match repaired.get_mut(f) {
                Some(slot) => *slot = pose,
                None => {
                    return Err(mab_motion::Error::Shape(format!(
                        "repaired frame {f} is past the end"
                    )))
                }
            }
            Ok(())
        })?;
        Ok(RepairOutcome {
            poses: repaired,
            report,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mab_model::methods::Kind;
    use mab_motion::fill::Method;

    fn cmu_rig() -> Skeleton {
        let path = mab_motion::cmu::data_dir().join("cmu/subjects/02/02.asf");
        mab_motion::asf::read_asf(&path).unwrap()
    }

    #[test]
    fn a_classical_filler_works_on_the_rig_or_on_cmu_joints_with_a_map() {
        let skel = cmu_rig();
        let spline = Filler::of_kind(Kind::Classical(Method::Spline), None).unwrap();
        let own = joint_map(&skel, &spline, None).unwrap();
        assert_eq!(own.names.len(), skel.points().len());
        // A caller's map is read against CMU's 31 joints: the built-in map passed back is
        // the built-in map.
        let (names, parents) = filler_joints(None);
        let builtin = builtin_map(&skel, &names, &parents).unwrap();
        let indices: Vec<i32> = builtin
            .points
            .iter()
            .map(|p| p.map_or(-1, |p| p as i32))
            .collect();
        let given = joint_map(&skel, &spline, Some(&indices)).unwrap();
        assert_eq!(given.points, builtin.points);
        assert_eq!(given.names, names);
        assert_eq!(given.parents, parents);
    }

    #[test]
    fn bad_maps_are_errors_of_their_kind() {
        let skel = cmu_rig();
        let spline = Filler::of_kind(Kind::Classical(Method::Spline), None).unwrap();
        let short = joint_map(&skel, &spline, Some(&[0, 1])).unwrap_err();
        assert!(matches!(short, Error::Shape(_)), "{short}");
        let none = joint_map(&skel, &spline, Some(&[-1; 31])).unwrap_err();
        assert!(matches!(none, Error::UnknownJoint(_)), "{none}");
        let mut past = vec![-1; 31];
        past[3] = skel.points().len() as i32;
        let e = joint_map(&skel, &spline, Some(&past)).unwrap_err();
        assert!(
            matches!(e, Error::UnknownJoint(_)) && e.to_string().contains("joint_map[3]"),
            "{e}"
        );
        let e = Filler::of_kind(Kind::Network, None).err().unwrap();
        assert!(matches!(e, Error::ModelRequired(_)), "{e}");
        // A rig none of whose points bears a CMU name maps nothing by the built-in rules.
        let names: Vec<String> = ["a", "b"].map(String::from).to_vec();
        let e = builtin_map(&skel, &names, &[None, Some(0)]).unwrap_err();
        assert!(matches!(e, Error::NothingMapped { joints: 2 }), "{e}");
    }
}
