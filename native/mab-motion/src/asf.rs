//! Acclaim skeleton files (`.asf`), as the CMU database writes them.
//!
//! Each bone becomes a [`Joint`] whose origin is the bone's start, i.e. the parent bone's end:
//! `offset` is the parent's bone vector (zero for children of the root, which start at the
//! root), `end` is the bone's own vector `direction * length`, `axis` the bone's `axis`
//! rotation (`axis a b c XYZ`: X applied first), and the channels follow `dof`. ASF directions
//! are in the world frame of the rest pose; since every local rotation is the identity at rest,
//! that is also each joint's own rest frame. The direction is normalised (files print it to six
//! digits) so that the bone vector's length is exactly the ASF `length`.
//!
//! The root is joint 0, named `root`: its channels follow `:root order`, its offset is
//! `:root position` and its `axis` is `:root orientation` composed in the `:root axis` order.
//!
//! Joints follow the `:bonedata` order (PROTOCOL.md's joint order for CMU skeletons). A file
//! whose `:bonedata` lists a bone before its parent is reordered as little as needed: each bone
//! is preceded by those of its ancestors not yet placed.
//!
//! Lengths stay in file units, with `metres_per_unit = 0.0254 / length` from `:units length`
//! (CMU's convention: the inch base is not written in the file; a file without it is taken as
//! inches). Angles are degrees unless `:units angle rad`. Bone translation (`tx`, `ty`,
//! `tz`) and length (`l`) degrees of freedom are rejected as unsupported; CMU has none.

use crate::rotation::compose_inner_first;
use crate::skeleton::{Axis, Channel, Joint, Skeleton, SourceFormat};
use crate::text::{self, numbers, quote};
use crate::{Error, Result};
use glam::{DQuat, DVec3};
use std::collections::HashMap;
use std::path::Path;

/// Reads an `.asf` file.
pub fn read_asf(path: &Path) -> Result<Skeleton> {
    let text = text::read_text(path)?;
    parse_asf(&text, path)
}

#[derive(Copy, Clone, PartialEq, Eq, Debug)]
enum Section {
    None,
    Units,
    Documentation,
    Root,
    Bonedata,
    Hierarchy,
    Skipped,
}

#[derive(Default)]
struct Bone {
    begin_line: usize,
    name: Option<String>,
    direction: Option<(DVec3, usize)>,
    length: Option<f64>,
    axis: Option<([f64; 3], [Axis; 3])>,
    dof: Vec<Channel>,
    /// Inside `limits`, whose continuation lines start with `(`.
    in_limits: bool,
}

struct RootSpec {
    order: Vec<Channel>,
    axis_order: [Axis; 3],
    position: DVec3,
    orientation: [f64; 3],
}

/// Parses the text of an `.asf` file; `file` names it in errors.
pub fn parse_asf(text: &str, file: &Path) -> Result<Skeleton> {
    let err = |line: usize, msg: String| Error::parse(file, line, msg);
    // Refuses what comes on `line` (`what` says it) while a bone block is still open.
    let no_open_bone = |open: &Option<Bone>, line: usize, what: &str, expected: &str| match open {
        Some(b) => Err(err(
            line,
            format!(
                "{what} inside the bone block begun at line {}{expected}",
                b.begin_line
            ),
        )),
        None => Ok(()),
    };
    let mut section = Section::None;
    let mut seen_sections: HashMap<String, usize> = HashMap::new();
    let mut units_length: Option<f64> = None;
    let mut degrees = true;
    let mut name: Option<String> = None;
    let mut root: Option<RootSpec> = None;
    let mut root_line = 0;
    let mut bones: Vec<(Bone, usize)> = Vec::new();
    let mut open_bone: Option<Bone> = None;
    // Hierarchy: (parent, child, line) in file order; resolved once every bone is known.
    let mut links: Vec<(String, String, usize)> = Vec::new();
    let mut hierarchy_state = 0u8; // 0 not begun, 1 inside begin..end, 2 ended

    for (ln, raw) in text::numbered_lines(text) {
        let content = raw.split('#').next().unwrap_or("");
        let toks: Vec<&str> = content.split_ascii_whitespace().collect();
        let Some(&first) = toks.first() else { continue };

        if let Some(keyword) = first.strip_prefix(':') {
            let what = format!("section {} starts", quote(first));
            no_open_bone(&open_bone, ln, &what, " (expected `end`)")?;
            if section == Section::Hierarchy && hierarchy_state == 1 {
                return Err(err(
                    ln,
                    format!(
                        "section {} starts inside :hierarchy (expected `end`)",
                        quote(first)
                    ),
                ));
            }
            let keyword = keyword.to_ascii_lowercase();
            if let Some(prev) = seen_sections.insert(keyword.clone(), ln) {
                return Err(err(
                    ln,
                    format!("section :{keyword} appears twice (first at line {prev})"),
                ));
            }
            section = match keyword.as_str() {
                "version" => Section::None,
                "name" => {
                    name = toks.get(1).map(|s| s.to_string());
                    Section::None
                }
                "units" => Section::Units,
                "documentation" => Section::Documentation,
                "root" => {
                    root_line = ln;
                    root = Some(RootSpec {
                        order: Vec::new(),
                        axis_order: [Axis::X, Axis::Y, Axis::Z],
                        position: DVec3::ZERO,
                        orientation: [0.0; 3],
                    });
                    Section::Root
                }
                "bonedata" => Section::Bonedata,
                "hierarchy" => Section::Hierarchy,
                // Sections mab has no use for (`:skin`, vendor extensions) are skipped whole.
                _ => Section::Skipped,
            };
            if !matches!(section, Section::None | Section::Skipped) && toks.len() > 1 {
                return Err(err(
                    ln,
                    format!("unexpected {} after :{keyword}", quote(toks[1])),
                ));
            }
            continue;
        }

        let key = first.to_ascii_lowercase();
        let args = &toks[1..];
        match section {
            Section::None => {
                return Err(err(
                    ln,
                    format!(
                        "expected a section keyword such as :units or :bonedata, found {}",
                        quote(first)
                    ),
                ))
            }
            Section::Documentation | Section::Skipped => {}
            Section::Units => match key.as_str() {
                "length" => {
                    let [v] = numbers::<1>(args, file, ln, "the length unit")?;
                    if v <= 0.0 {
                        return Err(err(ln, format!("length unit must be positive, not {v}")));
                    }
                    units_length = Some(v);
                }
                "angle" => match args {
                    [a] if a.eq_ignore_ascii_case("deg") => degrees = true,
                    [a] if a.eq_ignore_ascii_case("rad") => degrees = false,
                    _ => {
                        return Err(err(
                            ln,
                            format!(
                                "expected `angle deg` or `angle rad`, found {}",
                                quote(content.trim())
                            ),
                        ))
                    }
                },
                // mass and any other unit mab does not use
                _ => {}
            },
            Section::Root => {
                let Some(spec) = root.as_mut() else {
                    return Err(err(ln, "a :root entry outside :root".into()));
                };
                match key.as_str() {
                    "order" => spec.order = parse_root_order(args, file, ln)?,
                    "axis" => match args {
                        [order] => spec.axis_order = parse_axis_order(order, file, ln)?,
                        _ => {
                            return Err(err(
                                ln,
                                format!("expected `axis` and an order such as XYZ, found {}", quote(content.trim())),
                            ))
                        }
                    },
                    "position" => {
                        spec.position = DVec3::from(numbers::<3>(args, file, ln, "the root position")?)
                    }
                    "orientation" => {
                        spec.orientation = numbers::<3>(args, file, ln, "the root orientation")?
                    }
                    _ => {
                        return Err(err(
                            ln,
                            format!(
                                "unknown :root entry {} (expected order, axis, position or orientation)",
                                quote(first)
                            ),
                        ))
                    }
                }
            }
            Section::Bonedata => {
                if key == "begin" {
                    no_open_bone(&open_bone, ln, "`begin`", " (expected `end`)")?;
                    open_bone = Some(Bone {
                        begin_line: ln,
                        ..Bone::default()
                    });
                    continue;
                }
                let Some(bone) = open_bone.as_mut() else {
                    return Err(err(
                        ln,
                        format!("expected `begin` of a bone block, found {}", quote(first)),
                    ));
                };
                if key == "end" {
                    if let Some(b) = open_bone.take() {
                        check_bone(&b, file, ln)?;
                        bones.push((b, ln));
                    }
                    continue;
                }
                if bone.in_limits && first.starts_with('(') {
                    continue;
                }
                bone.in_limits = false;
                match key.as_str() {
                    "id" | "bodymass" | "cofmass" => {}
                    "name" => match args {
                        [n] => bone.name = Some(n.to_string()),
                        _ => {
                            return Err(err(
                                ln,
                                format!("expected `name` and one word, found {}", quote(content.trim())),
                            ))
                        }
                    },
                    "direction" => {
                        let d = DVec3::from(numbers::<3>(args, file, ln, "the bone direction")?);
                        bone.direction = Some((d, ln));
                    }
                    "length" => {
                        let [l] = numbers::<1>(args, file, ln, "the bone length")?;
                        if l < 0.0 {
                            return Err(err(ln, format!("bone length must not be negative, not {l}")));
                        }
                        bone.length = Some(l);
                    }
                    "axis" => {
                        if args.len() != 4 {
                            return Err(err(
                                ln,
                                format!(
                                    "expected `axis` with three angles and an order such as XYZ, found {} values",
                                    args.len()
                                ),
                            ));
                        }
                        let angles = numbers::<3>(&args[..3], file, ln, "the bone axis")?;
                        let order = parse_axis_order(args[3], file, ln)?;
                        bone.axis = Some((angles, order));
                    }
                    "dof" => bone.dof = parse_dof(args, file, ln)?,
                    "limits" => bone.in_limits = true,
                    _ => {
                        return Err(err(
                            ln,
                            format!(
                                "unknown bone entry {} (expected id, name, direction, length, axis, dof, limits or end)",
                                quote(first)
                            ),
                        ))
                    }
                }
            }
            Section::Hierarchy => match (hierarchy_state, key.as_str()) {
                (0, "begin") => hierarchy_state = 1,
                (1, "end") => hierarchy_state = 2,
                (1, _) => {
                    if args.is_empty() {
                        return Err(err(
                            ln,
                            format!(
                                "expected a parent followed by its children, found only {}",
                                quote(first)
                            ),
                        ));
                    }
                    for child in args {
                        links.push((first.to_string(), child.to_string(), ln));
                    }
                }
                (0, _) => {
                    return Err(err(
                        ln,
                        format!("expected `begin` of the hierarchy, found {}", quote(first)),
                    ))
                }
                _ => {
                    return Err(err(
                        ln,
                        format!("unexpected {} after the end of :hierarchy", quote(first)),
                    ))
                }
            },
        }
    }

    let eof = text::last_line_number(text);
    no_open_bone(&open_bone, eof, "unexpected end of file", "")?;
    let Some(root) = root else {
        return Err(err(eof, "unexpected end of file: no :root section".into()));
    };
    if root.order.is_empty() {
        return Err(err(root_line, ":root has no `order` line".into()));
    }
    if !seen_sections.contains_key("bonedata") {
        return Err(err(
            eof,
            "unexpected end of file: no :bonedata section".into(),
        ));
    }
    match hierarchy_state {
        0 => {
            return Err(err(
                eof,
                "unexpected end of file: no :hierarchy begin ... end".into(),
            ))
        }
        1 => {
            return Err(err(
                eof,
                "unexpected end of file inside :hierarchy (expected `end`)".into(),
            ))
        }
        _ => {}
    }

    build_skeleton(file, name, units_length, degrees, root, bones, links)
}

fn check_bone(b: &Bone, file: &Path, end_line: usize) -> Result<()> {
    let missing = |what: &str| {
        Error::parse(
            file,
            end_line,
            format!("bone block begun at line {} has no `{what}`", b.begin_line),
        )
    };
    let name = b.name.as_deref().ok_or_else(|| missing("name"))?;
    let (d, dline) = b.direction.ok_or_else(|| missing("direction"))?;
    let length = b.length.ok_or_else(|| missing("length"))?;
    if name.eq_ignore_ascii_case("root") {
        return Err(Error::parse(
            file,
            b.begin_line,
            "a bone may not be called `root` (the name of the :root)".to_string(),
        ));
    }
    if length > 0.0 && d.length() == 0.0 {
        return Err(Error::parse(
            file,
            dline,
            format!("bone {name:?} has length {length} but a zero direction"),
        ));
    }
    Ok(())
}

fn parse_axis(c: char) -> Option<Axis> {
    match c.to_ascii_uppercase() {
        'X' => Some(Axis::X),
        'Y' => Some(Axis::Y),
        'Z' => Some(Axis::Z),
        _ => None,
    }
}

/// `XYZ`, `ZYX`, ...: three distinct axes.
fn parse_axis_order(s: &str, file: &Path, line: usize) -> Result<[Axis; 3]> {
    let axes: Vec<Axis> = s.chars().filter_map(parse_axis).collect();
    let ok = s.chars().count() == 3
        && axes.len() == 3
        && axes[0] != axes[1]
        && axes[1] != axes[2]
        && axes[0] != axes[2];
    if !ok {
        return Err(Error::parse(
            file,
            line,
            format!(
                "expected an axis order of three distinct letters such as XYZ, found {}",
                quote(s)
            ),
        ));
    }
    Ok([axes[0], axes[1], axes[2]])
}

/// `:root order TX TY TZ RX RY RZ`.
fn parse_root_order(args: &[&str], file: &Path, line: usize) -> Result<Vec<Channel>> {
    let out = parse_channels(args, file, line, "root channel", |a| {
        let mut cs = a.chars();
        let (kind, axis) = (cs.next(), cs.next().and_then(parse_axis));
        match (kind.map(|k| k.to_ascii_uppercase()), axis, cs.next()) {
            (Some('T'), Some(ax), None) => Ok(Channel::Translation(ax)),
            (Some('R'), Some(ax), None) => Ok(Channel::Rotation(ax)),
            _ => Err(format!(
                "expected a root channel TX TY TZ RX RY or RZ, found {}",
                quote(a)
            )),
        }
    })?;
    if out.is_empty() {
        return Err(Error::parse(
            file,
            line,
            "`order` lists no channels".to_string(),
        ));
    }
    Ok(out)
}

/// A bone's `dof rx ry rz`.
fn parse_dof(args: &[&str], file: &Path, line: usize) -> Result<Vec<Channel>> {
    parse_channels(args, file, line, "degree of freedom", |a| {
        match a.to_ascii_lowercase().as_str() {
            "rx" => Ok(Channel::Rotation(Axis::X)),
            "ry" => Ok(Channel::Rotation(Axis::Y)),
            "rz" => Ok(Channel::Rotation(Axis::Z)),
            "tx" | "ty" | "tz" | "l" => Err(format!(
                "bone degree of freedom {} is not supported (only rx, ry, rz)",
                quote(a)
            )),
            _ => Err(format!(
                "expected a degree of freedom rx, ry or rz, found {}",
                quote(a)
            )),
        }
    })
}

/// The channels named by `args` on line `line`, each read by `channel` (which says why a
/// word is not one); a channel may be listed once (`what` names it in that error).
fn parse_channels(
    args: &[&str],
    file: &Path,
    line: usize,
    what: &str,
    channel: impl Fn(&str) -> std::result::Result<Channel, String>,
) -> Result<Vec<Channel>> {
    let mut out = Vec::with_capacity(args.len());
    for a in args {
        let ch = channel(a).map_err(|msg| Error::parse(file, line, msg))?;
        if out.contains(&ch) {
            return Err(Error::parse(
                file,
                line,
                format!("{what} {} listed twice", quote(a)),
            ));
        }
        out.push(ch);
    }
    Ok(out)
}

fn to_radians(v: f64, degrees: bool) -> f64 {
    if degrees {
        v.to_radians()
    } else {
        v
    }
}

fn build_skeleton(
    file: &Path,
    name: Option<String>,
    units_length: Option<f64>,
    degrees: bool,
    root: RootSpec,
    bones: Vec<(Bone, usize)>,
    links: Vec<(String, String, usize)>,
) -> Result<Skeleton> {
    let err = |line: usize, msg: String| Error::parse(file, line, msg);
    // Index 0 is the root; bone k is index k + 1.
    let mut index: HashMap<String, usize> = HashMap::new();
    index.insert("root".to_string(), 0);
    for (k, (b, _)) in bones.iter().enumerate() {
        let n = b.name.clone().unwrap_or_default();
        if index.insert(n.clone(), k + 1).is_some() {
            return Err(err(b.begin_line, format!("bone name {n:?} used twice")));
        }
    }
    let count = bones.len() + 1;
    let mut parent: Vec<Option<usize>> = vec![None; count];
    for (p, c, line) in &links {
        let pi = *index
            .get(p.as_str())
            .ok_or_else(|| err(*line, format!("unknown bone {} in :hierarchy", quote(p))))?;
        let ci = *index
            .get(c.as_str())
            .ok_or_else(|| err(*line, format!("unknown bone {} in :hierarchy", quote(c))))?;
        if ci == 0 {
            return Err(err(
                *line,
                "the root cannot be a child in :hierarchy".into(),
            ));
        }
        if ci == pi {
            return Err(err(*line, format!("bone {} is its own parent", quote(c))));
        }
        if parent[ci].is_some() {
            return Err(err(*line, format!("bone {} has a second parent", quote(c))));
        }
        parent[ci] = Some(pi);
    }
    for (k, (b, _)) in bones.iter().enumerate() {
        if parent[k + 1].is_none() {
            return Err(err(
                b.begin_line,
                format!(
                    "bone {:?} is not attached to the skeleton in :hierarchy",
                    b.name.as_deref().unwrap_or_default()
                ),
            ));
        }
    }

    // Parents first, otherwise the :bonedata order.
    let mut order: Vec<usize> = Vec::with_capacity(count);
    let mut placed = vec![false; count];
    placed[0] = true;
    order.push(0);
    for start in 1..count {
        let mut chain = Vec::new();
        let mut at = start;
        while !placed[at] {
            if chain.len() > count {
                let b = &bones[start - 1].0;
                return Err(err(
                    b.begin_line,
                    format!(
                        "bone {:?} is in a cycle of :hierarchy, not attached to the root",
                        b.name.as_deref().unwrap_or_default()
                    ),
                ));
            }
            chain.push(at);
            // Every non-root index has a parent (checked above).
            at = parent[at].unwrap_or(0);
        }
        for &i in chain.iter().rev() {
            placed[i] = true;
            order.push(i);
        }
    }
    let mut new_index = vec![0usize; count];
    for (n, &old) in order.iter().enumerate() {
        new_index[old] = n;
    }

    let vector = |old: usize| -> DVec3 {
        if old == 0 {
            return DVec3::ZERO;
        }
        let b = &bones[old - 1].0;
        let (d, _) = b.direction.unwrap_or((DVec3::ZERO, 0));
        let len = b.length.unwrap_or(0.0);
        if len == 0.0 {
            DVec3::ZERO
        } else {
            d.normalize() * len
        }
    };

    let root_axis = compose_inner_first(
        &root.axis_order,
        &root.orientation.map(|v| to_radians(v, degrees)),
    );
    let mut joints = Vec::with_capacity(count);
    for &old in &order {
        if old == 0 {
            joints.push(Joint {
                name: "root".to_string(),
                parent: None,
                offset: root.position,
                axis: root_axis,
                channels: root.order.clone(),
                end: None,
            });
            continue;
        }
        let b = &bones[old - 1].0;
        let p = parent[old].unwrap_or(0);
        let axis = match b.axis {
            Some((angles, order)) => {
                compose_inner_first(&order, &angles.map(|v| to_radians(v, degrees)))
            }
            None => DQuat::IDENTITY,
        };
        joints.push(Joint {
            name: b.name.clone().unwrap_or_default(),
            parent: Some(new_index[p]),
            offset: vector(p),
            axis,
            channels: b.dof.clone(),
            end: Some(vector(old)),
        });
    }

    let name = file
        .file_stem()
        .and_then(|s| s.to_str())
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .or(name)
        .unwrap_or_else(|| "asf".to_string());
    let skel = Skeleton {
        name,
        joints,
        metres_per_unit: 0.0254 / units_length.unwrap_or(1.0),
        angles_in_degrees: degrees,
        source: SourceFormat::Asf,
    };
    // What is built above always passes; `validate` guards against future edits here.
    skel.validate().map_err(|e| err(1, e.to_string()))?;
    Ok(skel)
}
