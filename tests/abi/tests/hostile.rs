//! Hostile input at the C ABI: the built `libmab.so`, loaded with libloading as a C caller
//! would, given NULL for every pointer argument of every export, empty, one-frame and
//! million-frame arrays, NaN and Inf, masks that observe nothing, lengths that do not match,
//! joint counts the model does not know, truncated and bit-flipped model files, and fine-tunes
//! cancelled at every stage. Every case asserts the status the header documents.
//!
//! The table in `docs/hostile_inputs.md` is written by these tests: each test owns one section
//! of it, and one row of its summary in README.md, and fails when the committed section or row
//! differs from what it saw. After a deliberate change, regenerate both with
//! `MAB_WRITE_TABLE=1 cargo test --profile test-release -p mab-abi-tests --test hostile`.
//!
//! Tests named `small_*` are quick and run under valgrind in `scripts/sanitize.sh`; the
//! `large_*` ones (a million frames, peak memory measured in a child process) run natively.

use std::collections::BTreeMap;
use std::ffi::{c_char, c_void, CStr, CString};
use std::path::{Path, PathBuf};
use std::ptr::{null, null_mut};
use std::sync::{Mutex, OnceLock};

#[macro_use]
mod common;
use common::*;

// ---------------------------------------------------------------------------------------------
// Status names and a scratch folder

fn status_name(s: Status) -> String {
    let name = f!(mab_status_name: fn(u32) -> *const c_char);
    unsafe { CStr::from_ptr(name(s)) }
        .to_string_lossy()
        .into_owned()
}

/// A private scratch folder for this process.
fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("mab-hostile-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

// ---------------------------------------------------------------------------------------------
// The table: each test records its cases and checks (or writes) its section of the document.

struct Row {
    case: String,
    status: String,
    message: String,
}

struct Table {
    section: &'static str,
    title: &'static str,
    rows: Vec<Row>,
}

const DOC: &str = "docs/hostile_inputs.md";
/// The README's summary of the table (a row a section) sits between the markers
/// `<!-- begin hostile-summary -->` and `<!-- end hostile-summary -->`.
const README: &str = "README.md";
/// Sections in document order: (name, title, test that owns it).
const SECTIONS: &[(&str, &str, &str)] = &[
    (
        "null",
        "NULL for every pointer argument",
        "small_null_pointers",
    ),
    ("shapes", "Shapes and values", "small_shapes_and_values"),
    ("files", "Mocap files", "small_mocap_files"),
    ("models", "Model files", "small_model_files"),
    (
        "cancel",
        "Fine-tunes cancelled at every stage",
        "small_fine_tune_cancelled",
    ),
    (
        "million",
        "A million frames (peak memory bounded)",
        "large_one_million_frames",
    ),
];

impl Table {
    fn new(section: &'static str, title: &'static str) -> Table {
        Table {
            section,
            title,
            rows: Vec::new(),
        }
    }

    /// A call that must return `want`; its message goes in the table.
    #[track_caller]
    fn expect(&mut self, case: impl Into<String>, want: Status, got: Status, e: &Err) {
        self.expect_from(case, want, got, e, true)
    }

    /// As `expect`; `has_err`: the function takes a message buffer (the `*_default` ones do
    /// not, and fail silently).
    #[track_caller]
    fn expect_from(
        &mut self,
        case: impl Into<String>,
        want: Status,
        got: Status,
        e: &Err,
        has_err: bool,
    ) {
        let case = case.into();
        assert_eq!(
            got,
            want,
            "{case}: got {} ({}), documented {}",
            status_name(got),
            e.text(),
            status_name(want)
        );
        assert_ne!(got, INTERNAL_PANIC, "{case}: a panic reached the boundary");
        let message = if got == OK {
            String::new()
        } else {
            let m = e.text();
            assert!(
                !m.is_empty() || !has_err,
                "{case}: failed without a message"
            );
            m
        };
        self.rows.push(Row {
            case,
            status: format!("`{}`", status_name(want)),
            message,
        });
    }

    /// Records a row for each case: `good` spoiled by it and called by `run` must return the
    /// case's status, with a message that holds the case's piece of text.
    #[track_caller]
    fn rows<A: Copy>(
        &mut self,
        e: &mut Err,
        good: A,
        run: &mut dyn FnMut(A, &mut Err) -> Status,
        cases: &[Case<A>],
    ) {
        for (case, spoil, want, says) in cases {
            let mut a = good;
            spoil(&mut a);
            let got = run(a, e);
            self.expect(*case, *want, got, e);
            assert!(
                e.text().contains(says),
                "{case}: the message {:?} does not say {says:?}",
                e.text()
            );
        }
    }

    /// A row whose status column is free text (a void function, an aggregate of many calls).
    fn note(&mut self, case: impl Into<String>, status: impl Into<String>, message: &str) {
        self.rows.push(Row {
            case: case.into(),
            status: status.into(),
            message: message.to_string(),
        });
    }

    fn render(&self) -> String {
        let mut s = format!(
            "### {}\n\n| case | status | message |\n| --- | --- | --- |\n",
            self.title
        );
        for r in &self.rows {
            s.push_str(&format!(
                "| {} | {} | {} |\n",
                cell(&r.case),
                r.status,
                cell(&clean(&r.message))
            ));
        }
        s
    }

    /// This section's row of the README's summary: its title (a link to its part of the
    /// table), how many rows it has, and how many of them returned each status.
    fn summary_row(&self) -> String {
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        let mut other = 0;
        for r in &self.rows {
            match r.status.find("`MAB_STATUS_") {
                Some(a) => {
                    let name = &r.status[a + 1..];
                    let name = &name[..name.find('`').unwrap_or(name.len())];
                    *counts.entry(name).or_default() += 1;
                }
                None => other += 1,
            }
        }
        let mut by_count: Vec<(&str, usize)> = counts.into_iter().collect();
        by_count.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(b.0)));
        let mut statuses: Vec<String> = by_count
            .iter()
            .map(|(name, n)| format!("`{name}` ×{n}"))
            .collect();
        if other > 0 {
            statuses.push(format!("described in the table ×{other}"));
        }
        let anchor: String = self
            .title
            .to_lowercase()
            .chars()
            .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-')
            .map(|c| if c == ' ' { '-' } else { c })
            .collect();
        format!(
            "| [{}]({DOC}#{anchor}) | {} | {} |",
            self.title,
            self.rows.len(),
            statuses.join(", ")
        )
    }

    /// Compares this section's row of the README's summary with the committed README, or
    /// writes it there with `MAB_WRITE_TABLE=1` (the other sections' rows kept, in
    /// [`SECTIONS`] order).
    fn finish_summary(&self) {
        let path = repo().join(README);
        let readme = std::fs::read_to_string(&path).unwrap();
        let (begin, end) = (
            "<!-- begin hostile-summary -->\n",
            "<!-- end hostile-summary -->\n",
        );
        let (a, b) = readme
            .find(begin)
            .and_then(|a| readme[a..].find(end).map(|b| (a + begin.len(), a + b)))
            .unwrap_or_else(|| panic!("{README} has no hostile-summary block"));
        let row = self.summary_row();
        let title_of = |line: &str| {
            line.strip_prefix("| [")
                .and_then(|l| l.split_once("]("))
                .map(|(t, _)| t.to_string())
        };
        if std::env::var_os("MAB_WRITE_TABLE").is_none() {
            assert!(
                readme[a..b].lines().any(|l| l == row),
                "{README}'s hostile-summary lacks this row (regenerate with MAB_WRITE_TABLE=1):\n{row}\n--- committed\n{}",
                &readme[a..b]
            );
            return;
        }
        let mut rows: BTreeMap<usize, String> = BTreeMap::new();
        for line in readme[a..b].lines() {
            if let Some(i) = title_of(line).and_then(|t| SECTIONS.iter().position(|s| s.1 == t)) {
                rows.insert(i, line.to_string());
            }
        }
        let own = SECTIONS
            .iter()
            .position(|s| s.0 == self.section)
            .expect("a section of SECTIONS");
        rows.insert(own, row);
        let mut block = String::from(
            "| hostile inputs (each row a part of the table) | calls | statuses returned |\n\
             | --- | ---: | --- |\n",
        );
        for line in rows.values() {
            block.push_str(line);
            block.push('\n');
        }
        let out = format!("{}{block}{}", &readme[..a], &readme[b..]);
        std::fs::write(&path, out).unwrap();
    }

    /// Compares this section with the committed document (and its summary row with the
    /// README), or writes them there with `MAB_WRITE_TABLE=1`.
    fn finish(self) {
        static LOCK: Mutex<()> = Mutex::new(());
        let _guard = LOCK.lock().unwrap_or_else(|p| p.into_inner());
        assert!(
            SECTIONS
                .iter()
                .any(|s| s.0 == self.section && s.1 == self.title),
            "section {} ({}) is not in SECTIONS",
            self.section,
            self.title
        );
        self.finish_summary();
        let path = repo().join(DOC);
        let begin = format!("<!-- begin {} -->\n", self.section);
        let end = format!("<!-- end {} -->\n", self.section);
        let body = self.render();
        let doc = std::fs::read_to_string(&path).unwrap_or_default();
        let current = doc
            .find(&begin)
            .and_then(|a| doc[a..].find(&end).map(|b| (a, a + b)))
            .map(|(a, b)| &doc[a + begin.len()..b]);
        if std::env::var_os("MAB_WRITE_TABLE").is_some() {
            let mut sections: BTreeMap<&str, String> = BTreeMap::new();
            for (name, _, _) in SECTIONS {
                let b = format!("<!-- begin {name} -->\n");
                let e = format!("<!-- end {name} -->\n");
                let old = doc
                    .find(&b)
                    .and_then(|x| doc[x..].find(&e).map(|y| (x, x + y)))
                    .map(|(x, y)| doc[x + b.len()..y].to_string())
                    .unwrap_or_default();
                sections.insert(name, old);
            }
            sections.insert(self.section, body);
            let mut out = String::from(DOC_HEAD);
            for (name, _, _) in SECTIONS {
                out.push_str(&format!(
                    "<!-- begin {name} -->\n{}<!-- end {name} -->\n\n",
                    sections[name]
                ));
            }
            out.push_str(DOC_TAIL);
            std::fs::write(&path, out).unwrap();
            return;
        }
        let owner = SECTIONS
            .iter()
            .find(|(n, _, _)| *n == self.section)
            .map(|(_, _, o)| *o)
            .unwrap_or("?");
        match current {
            Some(c) if c == body => {}
            Some(c) => panic!(
                "{DOC}, section `{}`, differs from what {owner} saw; if the change is meant, \
                 regenerate it (MAB_WRITE_TABLE=1 cargo test --profile test-release -p \
                 mab-abi-tests --test hostile).\n--- committed\n{c}\n--- seen\n{body}",
                self.section
            ),
            None => panic!(
                "{DOC} has no section `{}`; write it with MAB_WRITE_TABLE=1 (see the module \
                 comment)",
                self.section
            ),
        }
    }
}

const DOC_HEAD: &str = "# Hostile inputs at the C ABI

Generated by `tests/abi/tests/hostile.rs` (do not edit by hand): every row is a call that test
makes against the built `libmab.so` and the status and message it asserted. Each test checks
its section of this file, so the table cannot drift from the library; after a deliberate change
regenerate it with

```sh
MAB_WRITE_TABLE=1 cargo test --profile test-release -p mab-abi-tests --test hostile
```

Paths in messages are shown as `<tmp>` (the test's scratch folder) and `<data>` (the shared
data); 16-digit checksums as `<hex>`. Statuses are the values of `mab_status` in
`cbindings/mab.h`; no case may return `MAB_STATUS_INTERNAL_PANIC`.

";

const DOC_TAIL: &str = "";

/// Makes a message stable across machines: scratch and data paths, checksums.
fn clean(m: &str) -> String {
    let mut s = m.replace(scratch().to_str().unwrap(), "<tmp>");
    if let Ok(d) = data().canonicalize() {
        s = s.replace(d.to_str().unwrap(), "<data>");
    }
    s = s.replace(data().to_str().unwrap(), "<data>");
    // Sizes of the test's own model files change whenever their metadata does.
    let mut sized = String::new();
    let mut rest = s.as_str();
    while let Some(at) = rest.find(" bytes)") {
        let digits = rest[..at]
            .chars()
            .rev()
            .take_while(|c| c.is_ascii_digit())
            .count();
        let (head, number) = rest[..at].split_at(at - digits);
        sized.push_str(head);
        if digits >= 4 {
            sized.push_str("<n>");
        } else {
            sized.push_str(number);
        }
        sized.push_str(" bytes)");
        rest = &rest[at + 7..];
    }
    sized.push_str(rest);
    s = sized;
    // 16 hex digits in a row: a checksum.
    let chars: Vec<char> = s.chars().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < chars.len() {
        let run = chars[i..]
            .iter()
            .take_while(|c| c.is_ascii_hexdigit())
            .count();
        if run == 16 {
            out.push_str("<hex>");
            i += run;
        } else if run > 0 {
            out.extend(&chars[i..i + run]);
            i += run;
        } else {
            out.push(chars[i]);
            i += 1;
        }
    }
    out
}

fn cell(s: &str) -> String {
    if s.is_empty() {
        return "—".into();
    }
    s.replace('|', "\\|").replace('\n', " ")
}

// ---------------------------------------------------------------------------------------------
// The header: every export, its parameters, and which of them are pointers.

struct Proto {
    name: String,
    /// `return name(params)` with single spaces: what the signature check compares.
    text: String,
    /// (parameter name, is a pointer)
    params: Vec<(String, bool)>,
}

fn header_exports() -> Vec<Proto> {
    let raw = std::fs::read_to_string(repo().join("cbindings/mab.h")).expect("cbindings/mab.h");
    // Comments out, then each prototype is `<type> mab_<name>(...);` at the start of a line.
    let mut text = String::new();
    let mut rest = raw.as_str();
    while let Some(a) = rest.find("/*") {
        text.push_str(&rest[..a]);
        rest = rest[a..].find("*/").map_or("", |b| &rest[a + b + 2..]);
    }
    text.push_str(rest);
    let text: String = text
        .lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let mut out = Vec::new();
    for chunk in text.split(';') {
        let Some(open) = chunk.find('(') else {
            continue;
        };
        let head = &chunk[..open];
        let Some(name_start) = head.rfind(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        else {
            continue;
        };
        let name = &head[name_start + 1..];
        let line_start = head[..name_start].rfind('\n').map_or(0, |i| i + 1);
        let line = &head[line_start..];
        if !name.starts_with("mab_") || line.contains("typedef") || line.contains('#') {
            continue;
        }
        let decl = chunk[line_start..]
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        let inner = &chunk[open + 1..chunk.rfind(')').unwrap_or(chunk.len())];
        let params = if inner.trim() == "void" {
            Vec::new()
        } else {
            inner
                .split(',')
                .map(|p| {
                    let p = p.trim();
                    let n = p
                        .rsplit(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                        .next()
                        .unwrap_or("")
                        .to_string();
                    // `mab_progress_fn` is a typedef'd function pointer.
                    (n, p.contains('*') || p.contains("_fn "))
                })
                .collect()
        };
        out.push(Proto {
            name: name.to_string(),
            text: decl.replace("( ", "(").replace(" )", ")"),
            params,
        });
    }
    out
}

/// The prototypes this file calls, as the header had them when it was written. A mismatch
/// means a signature changed under the test: calling it with the old one would be undefined
/// behaviour, so the test stops instead.
const SIGNATURES: &str = "\
uint32_t mab_abi_version(void)
const char *mab_version(void)
const char *mab_status_name(uint32_t status)
mab_status mab_set_threads(size_t threads, char *err, size_t err_len)
mab_status mab_detect_options_default(mab_detect_options *out)
mab_status mab_detect(const float *positions, size_t positions_len, const uint8_t *mask, size_t mask_len, size_t frames, size_t points, const int32_t *parents, size_t parents_len, double fps, const mab_detect_options *options, mab_ranges **out, char *err, size_t err_len)
mab_status mab_detect_poses(const mab_skeleton *skeleton, const float *rotations, size_t rotations_len, const float *translations, size_t translations_len, const uint8_t *keyed, size_t keyed_len, size_t frames, double fps, const mab_detect_options *options, mab_ranges **out, char *err, size_t err_len)
mab_status mab_ranges_count(const mab_ranges *ranges, size_t *out, char *err, size_t err_len)
mab_status mab_ranges_get(const mab_ranges *ranges, size_t index, mab_range *out, char *err, size_t err_len)
void mab_ranges_free(mab_ranges *ranges)
size_t mab_method_count(void)
mab_status mab_method_at(size_t index, mab_method_info *out, char *err, size_t err_len)
mab_status mab_fill_options_default(mab_fill_options *out)
mab_status mab_fill(const mab_model *model, const float *positions, size_t positions_len, const uint8_t *mask, size_t mask_len, size_t frames, size_t points, const int32_t *parents, size_t parents_len, const mab_fill_options *options, float *out_positions, size_t out_positions_len, uint8_t *out_filled, size_t out_filled_len, float *out_confidence, size_t out_confidence_len, char *err, size_t err_len)
mab_status mab_model_load_default(mab_model **out, char *err, size_t err_len)
mab_status mab_model_load_file(const char *path, mab_model **out, char *err, size_t err_len)
mab_status mab_model_load_bytes(const uint8_t *bytes, size_t len, mab_model **out, char *err, size_t err_len)
void mab_model_free(mab_model *model)
mab_status mab_model_get_info(const mab_model *model, mab_model_info *out, char *err, size_t err_len)
mab_status mab_model_joint_name(const mab_model *model, size_t index, char *buf, size_t buf_len, size_t *out_len, char *err, size_t err_len)
mab_status mab_model_parents(const mab_model *model, int32_t *parents, size_t parents_len, char *err, size_t err_len)
mab_status mab_model_training_json(const mab_model *model, char *buf, size_t buf_len, size_t *out_len, char *err, size_t err_len)
mab_status mab_model_save(const mab_model *model, const char *path, char *err, size_t err_len)
mab_status mab_skeleton_new(const char *const *names, size_t joints, const int32_t *parents, size_t parents_len, const float *offsets, size_t offsets_len, const float *rest_orientations, size_t rest_orientations_len, const float *ends, size_t ends_len, mab_skeleton **out, char *err, size_t err_len)
void mab_skeleton_free(mab_skeleton *skeleton)
mab_status mab_skeleton_counts(const mab_skeleton *skeleton, size_t *joints, size_t *points, char *err, size_t err_len)
mab_status mab_skeleton_joint_name(const mab_skeleton *skeleton, size_t index, char *buf, size_t buf_len, size_t *out_len, char *err, size_t err_len)
mab_status mab_skeleton_point_name(const mab_skeleton *skeleton, size_t index, char *buf, size_t buf_len, size_t *out_len, char *err, size_t err_len)
mab_status mab_skeleton_parents(const mab_skeleton *skeleton, int32_t *parents, size_t parents_len, int32_t *point_parents, size_t point_parents_len, char *err, size_t err_len)
mab_status mab_skeleton_rest(const mab_skeleton *skeleton, float *offsets, size_t offsets_len, float *rest_orientations, size_t rest_orientations_len, float *ends, size_t ends_len, char *err, size_t err_len)
mab_status mab_motion_read(const char *path, const char *asf_path, mab_motion **out, char *err, size_t err_len)
void mab_motion_free(mab_motion *motion)
mab_status mab_motion_get_info(const mab_motion *motion, mab_motion_info *out, char *err, size_t err_len)
mab_status mab_motion_skeleton(const mab_motion *motion, mab_skeleton **out, char *err, size_t err_len)
mab_status mab_motion_pose_arrays(const mab_motion *motion, float *rotations, size_t rotations_len, float *translations, size_t translations_len, char *err, size_t err_len)
mab_status mab_motion_positions(const mab_motion *motion, float *positions, size_t positions_len, char *err, size_t err_len)
mab_status mab_skeleton_positions(const mab_skeleton *skeleton, const float *rotations, size_t rotations_len, const float *translations, size_t translations_len, size_t frames, float *out_positions, size_t out_positions_len, char *err, size_t err_len)
mab_status mab_repair_options_default(mab_repair_options *out)
mab_status mab_repair(const mab_model *model, const mab_skeleton *skeleton, const float *rotations, size_t rotations_len, const float *translations, size_t translations_len, const uint8_t *mask, size_t mask_len, size_t frames, const int32_t *joint_map, size_t joint_map_len, const mab_repair_options *options, mab_repair_result **out, char *err, size_t err_len)
mab_status mab_skeleton_map(const mab_model *model, const mab_skeleton *skeleton, int32_t *out_map, size_t out_map_len, char *err, size_t err_len)
void mab_repair_result_free(mab_repair_result *result)
mab_status mab_repair_result_counts(const mab_repair_result *result, mab_repair_counts *out, char *err, size_t err_len)
mab_status mab_repair_result_pose_arrays(const mab_repair_result *result, float *rotations, size_t rotations_len, float *translations, size_t translations_len, uint8_t *changed, size_t changed_len, char *err, size_t err_len)
mab_status mab_repair_result_bone(const mab_repair_result *result, size_t index, mab_bone_report *out, char *err, size_t err_len)
mab_status mab_repair_result_bone_name(const mab_repair_result *result, size_t index, char *buf, size_t buf_len, size_t *out_len, char *err, size_t err_len)
mab_status mab_repair_result_unmapped_name(const mab_repair_result *result, size_t index, char *buf, size_t buf_len, size_t *out_len, char *err, size_t err_len)
mab_status mab_repair_result_report_json(const mab_repair_result *result, char *buf, size_t buf_len, size_t *out_len, char *err, size_t err_len)
mab_status mab_train_options_default(mab_train_options *out)
mab_status mab_trainer_new(const mab_model *model, const char *const *joint_names, size_t joints, const int32_t *parents, size_t parents_len, const mab_layout_names *layout, const mab_train_options *options, mab_trainer **out, char *err, size_t err_len)
void mab_trainer_free(mab_trainer *trainer)
mab_status mab_trainer_add_clip(mab_trainer *trainer, const float *positions, size_t positions_len, const uint8_t *mask, size_t mask_len, size_t frames, double fps, char *err, size_t err_len)
mab_status mab_trainer_get_info(const mab_trainer *trainer, mab_trainer_info *out, char *err, size_t err_len)
mab_status mab_trainer_run(const mab_trainer *trainer, mab_progress_fn progress, void *user, mab_model **out, char *err, size_t err_len)
";

/// Exports being added to the header by other work, not yet covered here: named, so that any
/// other new export without hostile cases fails `small_null_pointers`.
const PENDING: &[&str] = &[];

// ---------------------------------------------------------------------------------------------
// Fixtures: handles of every kind, made through the ABI from real data.

struct Owned(H, unsafe extern "C" fn(H));

impl Drop for Owned {
    fn drop(&mut self) {
        unsafe { (self.1)(self.0) };
    }
}

fn model_free() -> unsafe extern "C" fn(H) {
    f!(mab_model_free: fn(H))
}

/// [`small_model_bytes`] with the default dropout, made once (loader.rs's `tiny` model).
fn tiny_model_bytes() -> &'static [u8] {
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(|| small_model_bytes(None))
}

fn tiny_model_file() -> &'static Path {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        let p = scratch().join("tiny.safetensors");
        std::fs::write(&p, tiny_model_bytes()).unwrap();
        p
    })
}

fn load_bytes(bytes: &[u8], e: &mut Err) -> (Status, H) {
    let load = f!(mab_model_load_bytes: fn(*const u8, usize, *mut H, *mut c_char, usize) -> Status);
    let mut h: H = null_mut();
    let s = unsafe { load(bytes.as_ptr(), bytes.len(), &mut h, e.p(), e.len()) };
    (s, h)
}

fn tiny_model() -> Owned {
    let mut e = Err::new();
    let (s, h) = load_bytes(tiny_model_bytes(), &mut e);
    assert_eq!(s, OK, "{}", e.text());
    Owned(h, model_free())
}

fn amc_path() -> PathBuf {
    data().join("cmu/subjects/02/02_01.amc")
}

/// The first `frames` frames of CMU 02_01 in `mab_repair`'s form, with its skeleton.
fn repair_take(frames: usize) -> AbiTake {
    abi_take(&amc_path()).first(frames)
}

/// Positions `(frames, 31, 3)` of CMU 14_06 (a long take), repeated to reach `frames`.
fn positions(frames: usize) -> Vec<f32> {
    static TAKE: OnceLock<Vec<f32>> = OnceLock::new();
    let take = TAKE.get_or_init(|| {
        use mab_motion::{io, kinematics};
        let (skel, clip) =
            io::read_motion(&data().join("cmu/subjects/14/14_06.amc"), None).unwrap();
        let p = kinematics::forward(&skel, &clip).unwrap();
        p.data.iter().map(|v| *v as f32).collect()
    });
    let mut out = Vec::with_capacity(frames * 93);
    while out.len() < frames * 93 {
        let n = (frames * 93 - out.len()).min(take.len());
        out.extend_from_slice(&take[..n]);
    }
    out
}

/// The first `points` points of each frame of `p` (`(frames, 31, 3)`).
fn first_points(p: &[f32], points: usize) -> Vec<f32> {
    p.chunks(93)
        .flat_map(|f| f[..3 * points].to_vec())
        .collect()
}

/// All observed but a left-arm gap (points 18..=20) over the middle third.
fn gap_mask(frames: usize, points: usize) -> Vec<u8> {
    let mut m = vec![1u8; frames * points];
    for f in frames / 3..(2 * frames / 3).max(frames / 3 + 1).min(frames) {
        for j in 18..=20.min(points - 1) {
            m[f * points + j] = 0;
        }
    }
    m
}

fn fill_defaults() -> FillOptions {
    defaults("mab_fill_options_default")
}

fn repair_defaults() -> RepairOptions {
    defaults("mab_repair_options_default")
}

fn detect_defaults() -> DetectOptions {
    defaults("mab_detect_options_default")
}

/// A mask over a take: the left arm (rig joints 18..=20) occluded over the middle third.
fn repair_mask(t: &AbiTake) -> Vec<u8> {
    let (frames, joints) = (t.info.frames, t.info.joints);
    let mut m = vec![1u8; frames * joints];
    for f in frames / 3..2 * frames / 3 {
        for j in 18..=20 {
            m[f * joints + j] = 0;
        }
    }
    m
}

/// Quick fine-tuning settings: `epochs` of `steps` steps of 4 windows.
fn quick_train(epochs: usize, steps: usize) -> TrainOptions {
    TrainOptions {
        epochs,
        batch: 4,
        max_steps_per_epoch: steps,
        ..defaults("mab_train_options_default")
    }
}

/// A trainer on the tiny model with one 900-frame clip.
fn trainer(model: H, o: &TrainOptions) -> Owned {
    let mut e = Err::new();
    let mut t: H = null_mut();
    assert_ok(
        unsafe { TrainerCall::new(model, o, &mut t).run(&mut e) },
        &e,
    );
    let t = Owned(t, f!(mab_trainer_free: fn(H)));
    let (p, v) = (positions(900), vec![1u8; 900 * 31]);
    assert_ok(
        unsafe { AddClipCall::new(t.0, &p, &v, 900).run(&mut e) },
        &e,
    );
    t
}

/// The handle a call made in `h`, freed by `free`, or, when the call failed, none.
fn made(s: Status, h: H, free: &str) -> Status {
    if s == OK {
        unsafe { sym::<unsafe extern "C" fn(H)>(&format!("{free}\0"))(h) };
    } else {
        assert!(h.is_null(), "a handle on failure");
    }
    s
}

// ---------------------------------------------------------------------------------------------
// NULL for every pointer argument of every export

/// One call of an export in the NULL cases: the parameter it passes as NULL ("" = none) and
/// the message buffer it passes.
struct Probe<'a> {
    nul: &'a str,
    err: *mut c_char,
    err_len: usize,
}

impl Probe<'_> {
    fn c<T>(&self, name: &str, p: *const T) -> *const T {
        if self.nul == name {
            null()
        } else {
            p
        }
    }
    fn m<T>(&self, name: &str, p: *mut T) -> *mut T {
        if self.nul == name {
            null_mut()
        } else {
            p
        }
    }
    /// A held call, with the parameter this probe names NULL.
    fn call<A: AbiCall>(&self, a: A) -> Status {
        unsafe { a.without(self.nul).call(self.err, self.err_len) }
    }
}

type Call<'a> = Box<dyn Fn(&Probe) -> Status + 'a>;

/// One export: the status of its valid call, the pointers it documents as optional (NULL =
/// "not wanted" or "the default": `MAB_STATUS_OK`), and the call.
struct Export<'a> {
    name: &'static str,
    base: Status,
    optional: &'static [&'static str],
    call: Call<'a>,
}

/// A function of the library by name, of the C signature `T`.
fn export_fn<T: Copy>(export: &str) -> T {
    sym(&format!("{export}\0"))
}

/// The exports `export(handle, out, err, err_len)` that write one `T` (a count or a struct):
/// the valid call on `h`, its parameter named `handle`.
fn get_into<T: Default>(p: &Probe, export: &str, handle: &str, h: H) -> Status {
    let f: unsafe extern "C" fn(H, *mut T, *mut c_char, usize) -> Status = export_fn(export);
    let mut out = T::default();
    unsafe { f(p.m(handle, h), p.m("out", &mut out), p.err, p.err_len) }
}

/// As [`get_into`] for item `index`: `export(handle, index, out, err, err_len)`.
fn get_at<T: Default>(p: &Probe, export: &str, handle: &str, h: H, index: usize) -> Status {
    let f: unsafe extern "C" fn(H, usize, *mut T, *mut c_char, usize) -> Status = export_fn(export);
    let mut out = T::default();
    unsafe {
        f(
            p.m(handle, h),
            index,
            p.m("out", &mut out),
            p.err,
            p.err_len,
        )
    }
}

/// The string exports `export(handle, index, buf, buf_len, out_len, err, err_len)`: name
/// `index` of `h` into a 64-byte buffer.
fn name_at(p: &Probe, export: &str, handle: &str, h: H, index: usize) -> Status {
    type F = unsafe extern "C" fn(
        H,
        usize,
        *mut c_char,
        usize,
        *mut usize,
        *mut c_char,
        usize,
    ) -> Status;
    let mut buf = [0 as c_char; 64];
    let mut len = 0usize;
    let (b, l) = (p.m("buf", buf.as_mut_ptr()), p.m("out_len", &mut len));
    unsafe { export_fn::<F>(export)(p.m(handle, h), index, b, 64, l, p.err, p.err_len) }
}

/// The JSON exports `export(handle, buf, buf_len, out_len, err, err_len)`, into 64 KiB.
fn json_of(p: &Probe, export: &str, handle: &str, h: H) -> Status {
    type F = unsafe extern "C" fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status;
    let mut buf = vec![0 as c_char; 1 << 16];
    let mut len = 0usize;
    let (b, l) = (p.m("buf", buf.as_mut_ptr()), p.m("out_len", &mut len));
    unsafe { export_fn::<F>(export)(p.m(handle, h), b, buf.len(), l, p.err, p.err_len) }
}

/// The exports `export(handle, out_1, len_1, ..., err, err_len)` that write one to three
/// arrays, each `(parameter, elements)`: into zeroed buffers (`u32`s, room and alignment for
/// any element type of theirs; the C signature takes them as `void *`, as a C caller's cast).
fn arrays_of(p: &Probe, export: &str, handle: &str, h: H, arrays: &[(&str, usize)]) -> Status {
    type V = *mut c_void;
    let mut bufs: Vec<Vec<u32>> = arrays.iter().map(|(_, n)| vec![0u32; *n]).collect();
    let o: Vec<(V, usize)> = (arrays.iter().zip(&mut bufs))
        .map(|((name, n), b)| (p.m(name, b.as_mut_ptr() as V), *n))
        .collect();
    let (h, e, el) = (p.m(handle, h), p.err, p.err_len);
    unsafe {
        match o[..] {
            [(a, al)] => {
                export_fn::<unsafe extern "C" fn(H, V, usize, *mut c_char, usize) -> Status>(export)(
                    h, a, al, e, el,
                )
            }
            [(a, al), (b, bl)] => export_fn::<
                unsafe extern "C" fn(H, V, usize, V, usize, *mut c_char, usize) -> Status,
            >(export)(h, a, al, b, bl, e, el),
            [(a, al), (b, bl), (c, cl)] => export_fn::<
                unsafe extern "C" fn(H, V, usize, V, usize, V, usize, *mut c_char, usize) -> Status,
            >(export)(h, a, al, b, bl, c, cl, e, el),
            _ => unreachable!("one to three arrays"),
        }
    }
}

/// The `*_options_default` exports, which take no message buffer.
fn default_into<T: Default>(p: &Probe, export: &str) -> Status {
    let mut out = T::default();
    unsafe { export_fn::<unsafe extern "C" fn(*mut T) -> Status>(export)(p.m("out", &mut out)) }
}

/// A held call that makes a handle (`make` builds it around the handle's slot), with the
/// parameter the probe names NULL; a handle made is freed by `free`.
fn making<A: AbiCall>(p: &Probe, make: impl Fn(*mut H) -> A, free: &str) -> Status {
    let mut h: H = null_mut();
    let s = p.call(make(&mut h));
    made(s, h, free)
}

#[test]
fn small_null_pointers() {
    let exports = header_exports();
    // The signatures this file calls are the header's.
    let expected: BTreeMap<&str, &str> = SIGNATURES
        .lines()
        .map(|l| {
            let name = l[..l.find('(').unwrap()].rsplit([' ', '*']).next().unwrap();
            (name, l)
        })
        .collect();
    let in_header: BTreeMap<&str, &Proto> = exports.iter().map(|p| (p.name.as_str(), p)).collect();
    for (name, sig) in &expected {
        let p = in_header
            .get(name)
            .unwrap_or_else(|| panic!("{name} is no longer in cbindings/mab.h"));
        assert_eq!(
            &p.text, sig,
            "the signature of {name} changed in cbindings/mab.h; update hostile.rs before \
             calling it"
        );
    }
    for p in &exports {
        assert!(
            expected.contains_key(p.name.as_str()) || PENDING.contains(&p.name.as_str()),
            "{} is exported but has no hostile-input cases in hostile.rs",
            p.name
        );
    }

    let model = tiny_model();
    let motion = read_motion(&amc_path());
    let skel = motion_skeleton(&motion);
    let minfo = motion_info(&motion);
    let take = repair_take(90);
    let (frames, joints) = (take.info.frames, take.info.joints);
    let rmask = repair_mask(&take);
    let p50 = positions(50);
    let m50 = gap_mask(50, 31);
    let fo = fill_defaults();
    let ro = repair_defaults();
    let dopt = detect_defaults();
    let to = quick_train(1, 1);
    let tr = trainer(model.0, &to);
    let amc = cpath(&amc_path());
    let asf = cpath(&data().join("cmu/subjects/02/02.asf"));
    let model_bytes = tiny_model_bytes();
    let saved = cpath(&scratch().join("null-save.safetensors"));
    let ranges = {
        // A 6 cm jump of the left wrist: at least one range to read back.
        let mut spiked = positions(200);
        spiked[3 * (100 * 31 + 20)] += 0.06;
        let mut h: H = null_mut();
        let detect = DetectCall {
            options: null(),
            ..DetectCall::new(&spiked, 200, &dopt, &mut h)
        };
        assert_eq!(unsafe { detect.call(null_mut(), 0) }, OK);
        let r = Owned(h, f!(mab_ranges_free: fn(H)));
        assert!(!ranges_of(r.0).is_empty(), "the spike is found");
        r
    };
    let repaired = |model: H, mask: &[u8], map: Option<&[i32]>, o: Option<&RepairOptions>| {
        let mut h: H = null_mut();
        let (joint_map, joint_map_len) = opt(map);
        let call = RepairCall {
            joint_map,
            joint_map_len,
            options: o.map_or(null(), |o| o),
            ..RepairCall::new(
                model,
                take.skel.0,
                &take.rotations,
                &take.translations,
                mask,
                frames,
                &mut h,
            )
        };
        let mut e = Err::new();
        assert_ok(unsafe { call.run(&mut e) }, &e);
        Owned(h, f!(mab_repair_result_free: fn(H)))
    };
    let result = repaired(null_mut(), &rmask, None, None);
    // A result with an unmapped rig joint: the network's map leaves out the left hand, which
    // is masked, so no mapped point pins it.
    let unmapped = {
        let mut map: Vec<i32> = (0..31).collect();
        map[22] = -1;
        map[23] = -1;
        let o = RepairOptions {
            fill: FillOptions { method: 3, ..fo },
            ..ro
        };
        let mut m = vec![1u8; frames * joints];
        for f in 30..60 {
            m[f * joints + 18..(f + 1) * joints].fill(0);
        }
        let r = repaired(model.0, &m, Some(&map), Some(&o));
        let mut rc = RepairCounts::default();
        let counts =
            f!(mab_repair_result_counts: fn(H, *mut RepairCounts, *mut c_char, usize) -> Status);
        assert_eq!(unsafe { counts(r.0, &mut rc, null_mut(), 0) }, OK);
        assert!(rc.unmapped > 0, "{rc:?}");
        r
    };
    let names: Vec<CString> = mab_motion::masks::CMU_JOINTS.iter().map(|n| c(n)).collect();
    let name_ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
    let cmu_parents: Vec<i32> = mab_motion::masks::CMU_PARENTS
        .iter()
        .map(|p| p.map_or(-1, |p| p as i32))
        .collect();
    let cmu_layout = [
        c("root"),
        c("lclavicle"),
        c("rclavicle"),
        c("head"),
        c("lfoot"),
        c("rfoot"),
    ];
    let layout = layout_names(&cmu_layout);
    let leg = Leg::new();
    let leg_ptrs = leg.name_ptrs();
    let leg_rots = [
        1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
    ];
    // The valid calls of the long exports, held as their arguments; their outputs live here.
    let mut op = vec![0f32; p50.len()];
    let mut of = vec![0u8; m50.len()];
    let mut oc = vec![0f32; m50.len()];
    let fill = FillCall {
        parents: cmu_parents.as_ptr(),
        parents_len: 31,
        ..FillCall::new(model.0, &p50, &m50, 50, &fo, &mut op, &mut of).with_confidence(&mut oc)
    };
    let detect = |out: *mut H| DetectCall {
        mask: m50.as_ptr(),
        mask_len: m50.len(),
        parents: cmu_parents.as_ptr(),
        parents_len: 31,
        ..DetectCall::new(&p50, 50, &dopt, out)
    };
    let keyed = vec![1u8; frames * joints];
    let detect_poses = |out: *mut H| DetectPosesCall {
        keyed: keyed.as_ptr(),
        keyed_len: keyed.len(),
        options: &dopt,
        ..DetectPosesCall::new(
            take.skel.0,
            &take.rotations,
            &take.translations,
            frames,
            120.0,
            out,
        )
    };
    let mut skeleton_out = vec![0f32; frames * minfo.points * 3];
    let skeleton_positions = PositionsCall::new(
        take.skel.0,
        &take.rotations,
        &take.translations,
        frames,
        &mut skeleton_out,
    );
    let identity: Vec<i32> = (0..31).collect();
    let repair = |out: *mut H| RepairCall {
        joint_map: identity.as_ptr(),
        joint_map_len: 31,
        options: &ro,
        ..RepairCall::new(
            model.0,
            take.skel.0,
            &take.rotations,
            &take.translations,
            &rmask,
            frames,
            out,
        )
    };
    let skeleton_new = |out: *mut H| SkeletonCall {
        rest_orientations: leg_rots.as_ptr(),
        rest_orientations_len: 12,
        ends: leg.ends.as_ptr(),
        ends_len: 9,
        ..SkeletonCall::new(&leg_ptrs, &leg.parents, &leg.offsets, out)
    };
    // The model's own joint set, given explicitly, so that names and parents are read.
    let trainer_new = |out: *mut H| TrainerCall {
        joint_names: name_ptrs.as_ptr(),
        joints: 31,
        parents: cmu_parents.as_ptr(),
        parents_len: 31,
        layout: &layout,
        ..TrainerCall::new(model.0, &to, out)
    };
    let valid50 = vec![1u8; 50 * 31];
    let add_clip = AddClipCall::new(tr.0, &p50, &valid50, 50);
    let mut steps: Vec<(usize, f64)> = Vec::new();
    let user = &mut steps as *mut Vec<(usize, f64)> as *mut c_void;
    let run = |out: *mut H| RunCall::new(tr.0, Some(record_steps), user, out);

    let model_h = model.0;
    let mut list: Vec<Export> = Vec::new();
    macro_rules! export {
        ($name:literal, $base:expr, [$($opt:literal),*], $call:expr) => {
            list.push(Export { name: $name, base: $base, optional: &[$($opt),*], call: Box::new($call) })
        };
    }
    // 0 threads is always refused, whether or not the pools have started.
    export!("mab_set_threads", INVALID_VALUE, [], |p| unsafe {
        f!(mab_set_threads: fn(usize, *mut c_char, usize) -> Status)(0, p.err, p.err_len)
    });
    export!("mab_detect_options_default", OK, [], |p| {
        default_into::<DetectOptions>(p, "mab_detect_options_default")
    });
    export!("mab_detect", OK, ["mask", "parents", "options"], |p| {
        making(p, detect, "mab_ranges_free")
    });
    export!("mab_detect_poses", OK, ["keyed", "options"], |p| {
        making(p, detect_poses, "mab_ranges_free")
    });
    export!("mab_ranges_count", OK, [], |p| {
        get_into::<usize>(p, "mab_ranges_count", "ranges", ranges.0)
    });
    export!("mab_ranges_get", OK, [], |p| {
        get_at::<Range>(p, "mab_ranges_get", "ranges", ranges.0, 0)
    });
    export!("mab_method_at", OK, [], |p| unsafe {
        let mut info = MethodInfo::default();
        f!(mab_method_at: fn(usize, *mut MethodInfo, *mut c_char, usize) -> Status)(
            0,
            p.m("out", &mut info),
            p.err,
            p.err_len,
        )
    });
    export!("mab_fill_options_default", OK, [], |p| {
        default_into::<FillOptions>(p, "mab_fill_options_default")
    });
    export!(
        "mab_fill",
        OK,
        ["model", "parents", "options", "out_confidence"],
        |p| p.call(fill)
    );
    export!("mab_model_load_default", OK, [], |p| unsafe {
        let mut h: H = null_mut();
        let s = f!(mab_model_load_default: fn(*mut H, *mut c_char, usize) -> Status)(
            p.m("out", &mut h),
            p.err,
            p.err_len,
        );
        // Until a default model is embedded its valid call is NO_DEFAULT_MODEL.
        if s == NO_DEFAULT_MODEL {
            OK
        } else {
            made(s, h, "mab_model_free")
        }
    });
    export!("mab_model_load_file", OK, [], |p| unsafe {
        let mut h: H = null_mut();
        let path = cpath(tiny_model_file());
        let load = f!(mab_model_load_file: fn(*const c_char, *mut H, *mut c_char, usize) -> Status);
        made(
            load(
                p.c("path", path.as_ptr()),
                p.m("out", &mut h),
                p.err,
                p.err_len,
            ),
            h,
            "mab_model_free",
        )
    });
    export!("mab_model_load_bytes", OK, [], |p| unsafe {
        let mut h: H = null_mut();
        let load =
            f!(mab_model_load_bytes: fn(*const u8, usize, *mut H, *mut c_char, usize) -> Status);
        let s = load(
            p.c("bytes", model_bytes.as_ptr()),
            model_bytes.len(),
            p.m("out", &mut h),
            p.err,
            p.err_len,
        );
        made(s, h, "mab_model_free")
    });
    export!("mab_model_get_info", OK, [], |p| {
        get_into::<ModelInfo>(p, "mab_model_get_info", "model", model_h)
    });
    export!("mab_model_joint_name", OK, ["model", "out_len"], |p| {
        name_at(p, "mab_model_joint_name", "model", model_h, 3)
    });
    export!("mab_model_parents", OK, [], |p| {
        arrays_of(p, "mab_model_parents", "model", model_h, &[("parents", 31)])
    });
    export!("mab_model_training_json", OK, ["out_len"], |p| {
        json_of(p, "mab_model_training_json", "model", model_h)
    });
    export!("mab_model_save", OK, [], |p| unsafe {
        let save = f!(mab_model_save: fn(H, *const c_char, *mut c_char, usize) -> Status);
        save(
            p.m("model", model_h),
            p.c("path", saved.as_ptr()),
            p.err,
            p.err_len,
        )
    });
    export!("mab_skeleton_new", OK, ["rest_orientations", "ends"], |p| {
        making(p, skeleton_new, "mab_skeleton_free")
    });
    export!(
        "mab_skeleton_counts",
        OK,
        ["joints", "points"],
        |p| unsafe {
            let (mut j, mut k) = (0usize, 0usize);
            let counts = f!(mab_skeleton_counts: fn(H, *mut usize, *mut usize, *mut c_char, usize) -> Status);
            counts(
                p.m("skeleton", skel.0),
                p.m("joints", &mut j),
                p.m("points", &mut k),
                p.err,
                p.err_len,
            )
        }
    );
    export!("mab_skeleton_joint_name", OK, ["out_len"], |p| {
        name_at(p, "mab_skeleton_joint_name", "skeleton", skel.0, 1)
    });
    export!("mab_skeleton_point_name", OK, ["out_len"], |p| {
        name_at(p, "mab_skeleton_point_name", "skeleton", skel.0, 1)
    });
    export!(
        "mab_skeleton_parents",
        OK,
        ["parents", "point_parents"],
        |p| {
            let arrays = [("parents", minfo.joints), ("point_parents", minfo.points)];
            arrays_of(p, "mab_skeleton_parents", "skeleton", skel.0, &arrays)
        }
    );
    export!(
        "mab_skeleton_rest",
        OK,
        ["offsets", "rest_orientations", "ends"],
        |p| {
            let j = minfo.joints;
            let arrays = [
                ("offsets", j * 3),
                ("rest_orientations", j * 4),
                ("ends", j * 3),
            ];
            arrays_of(p, "mab_skeleton_rest", "skeleton", skel.0, &arrays)
        }
    );
    export!("mab_motion_read", OK, ["asf_path"], |p| unsafe {
        let mut h: H = null_mut();
        let read = f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status);
        let s = read(
            p.c("path", amc.as_ptr()),
            p.c("asf_path", asf.as_ptr()),
            p.m("out", &mut h),
            p.err,
            p.err_len,
        );
        made(s, h, "mab_motion_free")
    });
    export!("mab_motion_get_info", OK, [], |p| {
        get_into::<MotionInfo>(p, "mab_motion_get_info", "motion", motion.0)
    });
    export!("mab_motion_skeleton", OK, [], |p| unsafe {
        let mut h: H = null_mut();
        let sk = f!(mab_motion_skeleton: fn(H, *mut H, *mut c_char, usize) -> Status);
        made(
            sk(
                p.m("motion", motion.0),
                p.m("out", &mut h),
                p.err,
                p.err_len,
            ),
            h,
            "mab_skeleton_free",
        )
    });
    export!(
        "mab_motion_pose_arrays",
        OK,
        ["rotations", "translations"],
        |p| {
            let (f, j) = (minfo.frames, minfo.joints);
            let arrays = [("rotations", f * j * 4), ("translations", f * 3)];
            arrays_of(p, "mab_motion_pose_arrays", "motion", motion.0, &arrays)
        }
    );
    export!("mab_motion_positions", OK, [], |p| {
        let arrays = [("positions", minfo.frames * minfo.points * 3)];
        arrays_of(p, "mab_motion_positions", "motion", motion.0, &arrays)
    });
    export!("mab_skeleton_positions", OK, [], |p| p
        .call(skeleton_positions));
    export!("mab_repair_options_default", OK, [], |p| {
        default_into::<RepairOptions>(p, "mab_repair_options_default")
    });
    export!("mab_repair", OK, ["model", "joint_map", "options"], |p| {
        making(p, repair, "mab_repair_result_free")
    });
    export!("mab_skeleton_map", OK, ["model"], |p| unsafe {
        let mut map = [0i32; 31];
        let map_fn = f!(mab_skeleton_map: fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status);
        map_fn(
            p.m("model", model_h),
            p.m("skeleton", skel.0),
            p.m("out_map", map.as_mut_ptr()),
            31,
            p.err,
            p.err_len,
        )
    });
    export!("mab_repair_result_counts", OK, [], |p| {
        get_into::<RepairCounts>(p, "mab_repair_result_counts", "result", result.0)
    });
    export!(
        "mab_repair_result_pose_arrays",
        OK,
        ["rotations", "translations", "changed"],
        |p| {
            let (r, t, c) = (take.rotations.len(), take.translations.len(), rmask.len());
            let arrays = [("rotations", r), ("translations", t), ("changed", c)];
            arrays_of(
                p,
                "mab_repair_result_pose_arrays",
                "result",
                result.0,
                &arrays,
            )
        }
    );
    export!("mab_repair_result_bone", OK, [], |p| {
        get_at::<BoneReport>(p, "mab_repair_result_bone", "result", result.0, 0)
    });
    export!("mab_repair_result_bone_name", OK, ["out_len"], |p| {
        name_at(p, "mab_repair_result_bone_name", "result", result.0, 0)
    });
    export!("mab_repair_result_unmapped_name", OK, ["out_len"], |p| {
        name_at(
            p,
            "mab_repair_result_unmapped_name",
            "result",
            unmapped.0,
            0,
        )
    });
    export!("mab_repair_result_report_json", OK, ["out_len"], |p| {
        json_of(p, "mab_repair_result_report_json", "result", result.0)
    });
    export!("mab_train_options_default", OK, [], |p| {
        default_into::<TrainOptions>(p, "mab_train_options_default")
    });
    export!("mab_trainer_new", OK, ["layout", "options"], |p| {
        making(p, trainer_new, "mab_trainer_free")
    });
    export!("mab_trainer_add_clip", OK, [], |p| p.call(add_clip));
    export!("mab_trainer_get_info", OK, [], |p| {
        get_into::<TrainerInfo>(p, "mab_trainer_get_info", "trainer", tr.0)
    });
    export!("mab_trainer_run", OK, ["progress", "user"], |p| {
        making(p, run, "mab_model_free")
    });

    let mut table = Table::new("null", "NULL for every pointer argument");
    let mut err_rows = 0;
    for x in &list {
        let proto = in_header[x.name];
        let mut e = Err::new();
        let base = (x.call)(&Probe {
            nul: "",
            err: e.p(),
            err_len: e.len(),
        });
        assert_eq!(
            base,
            x.base,
            "{}: the valid call gave {} ({})",
            x.name,
            status_name(base),
            e.text()
        );
        for (param, pointer) in &proto.params {
            if !pointer {
                continue;
            }
            if param == "err" {
                // No message buffer: the same status, nothing written anywhere.
                let s = (x.call)(&Probe {
                    nul: "",
                    err: null_mut(),
                    err_len: 1024,
                });
                assert_eq!(s, x.base, "{}: err = NULL", x.name);
                err_rows += 1;
                continue;
            }
            let want = if x.optional.contains(&param.as_str()) {
                OK
            } else {
                NULL_ARGUMENT
            };
            let s = (x.call)(&Probe {
                nul: param,
                err: e.p(),
                err_len: e.len(),
            });
            let has_err = proto.params.iter().any(|(n, _)| n == "err");
            table.expect_from(
                format!("`{}`: `{param}` = NULL", x.name),
                want,
                s,
                &e,
                has_err,
            );
        }
    }
    let covered: Vec<&str> = list.iter().map(|x| x.name).collect();
    let frees = [
        "mab_ranges_free",
        "mab_model_free",
        "mab_skeleton_free",
        "mab_motion_free",
        "mab_repair_result_free",
        "mab_trainer_free",
    ];
    for free in frees {
        unsafe { sym::<unsafe extern "C" fn(H)>(&format!("{free}\0"))(null_mut()) };
        table.note(format!("`{free}(NULL)`"), "ignored (returns nothing)", "");
    }
    // The version calls take no pointers and cannot fail.
    let version = unsafe { CStr::from_ptr(f!(mab_version: fn() -> *const c_char)()) };
    assert!(!version.to_bytes().is_empty());
    assert_eq!(status_name(1000), "MAB_STATUS_UNKNOWN");
    table.note(
        "`mab_status_name(1000)` (no such status)",
        "`\"MAB_STATUS_UNKNOWN\"`",
        "",
    );
    let no_pointer_args = [
        "mab_abi_version",
        "mab_version",
        "mab_status_name",
        "mab_method_count",
    ];
    for p in &exports {
        let n = p.name.as_str();
        assert!(
            covered.contains(&n)
                || frees.contains(&n)
                || no_pointer_args.contains(&n)
                || PENDING.contains(&n),
            "{n}: no NULL cases"
        );
    }
    table.note(
        format!("`err` = NULL with `err_len` 1024 ({err_rows} exports)"),
        "the status of the same call with a buffer",
        "",
    );
    table.finish();
}

unsafe extern "C" fn record_steps(
    user: *mut c_void,
    _epoch: usize,
    step: usize,
    loss: f64,
) -> bool {
    if !user.is_null() {
        let seen = unsafe { &mut *(user as *mut Vec<(usize, f64)>) };
        seen.push((step, loss));
    }
    true
}

// ---------------------------------------------------------------------------------------------
// Shapes and values: empty, one frame, NaN/Inf, nothing observed, lengths that disagree,
// joint counts the model does not know.

/// Output buffers for `mab_fill` cases, large enough for any of them: filled with 7 before
/// each call, which must leave them so when it fails.
struct FillOut {
    positions: Vec<f32>,
    filled: Vec<u8>,
    confidence: Vec<f32>,
}

impl FillOut {
    /// Room for `frames` × `points`.
    fn new(frames: usize, points: usize) -> FillOut {
        let n = frames * points;
        FillOut {
            positions: vec![7.0; 3 * n],
            filled: vec![7; n],
            confidence: vec![7.0; n],
        }
    }

    /// The valid fill of `p` `(frames, 31, 3)` under `m` into the first entries of these
    /// buffers, with the confidence.
    fn call(&mut self, model: H, p: &[f32], m: &[u8], frames: usize, o: &FillOptions) -> FillCall {
        let (positions, filled) = (&mut self.positions[..p.len()], &mut self.filled[..m.len()]);
        FillCall::new(model, p, m, frames, o, positions, filled)
            .with_confidence(&mut self.confidence[..m.len()])
    }

    /// Runs `a` (its outputs these buffers, at `a`'s lengths).
    fn run(&mut self, a: FillCall, e: &mut Err) -> Status {
        self.positions.fill(7.0);
        self.filled.fill(7);
        self.confidence.fill(7.0);
        let a = FillCall {
            out_positions: self.positions.as_mut_ptr(),
            out_filled: self.filled.as_mut_ptr(),
            out_confidence: if a.out_confidence.is_null() {
                null_mut()
            } else {
                self.confidence.as_mut_ptr()
            },
            ..a
        };
        let s = unsafe { a.run(e) };
        if s != OK {
            assert!(
                self.positions.iter().all(|v| *v == 7.0) && self.filled.iter().all(|v| *v == 7),
                "outputs written on failure"
            );
        }
        s
    }
}

/// Sets the three output lengths of a fill for `n` position values.
fn fill_outputs(a: &mut FillCall, n: usize) {
    (a.out_positions_len, a.out_filled_len, a.out_confidence_len) = (n, n / 3, n / 3);
}

#[test]
fn small_shapes_and_values() {
    let mut t = Table::new("shapes", "Shapes and values");
    let mut e = Err::new();
    let model = tiny_model();
    let fo = fill_defaults();
    let p = positions(60);
    let m = gap_mask(60, 31);
    let mut out = FillOut::new(60, 32);
    let base = out.call(null_mut(), &p, &m, 60, &fo);
    assert_eq!(out.run(base, &mut e), OK, "{}", e.text());
    let base_out = out.positions[..p.len()].to_vec();
    assert!(base_out.iter().all(|v| v.is_finite()));
    assert_eq!(
        out.filled[..m.len()].iter().filter(|f| **f == 1).count(),
        20 * 3
    );
    let (pl, ml) = (p.len(), m.len());
    let net = FillOptions { method: 3, ..fo };
    let (linear, pca) = (
        FillOptions { method: 1, ..fo },
        FillOptions { method: 2, ..fo },
    );
    let networked = |a: &mut FillCall| (a.model, a.options) = (model.0, &net);
    // One frame: the first of the clip, and a mask with one point missing.
    let mut one_gap = [1u8; 31];
    one_gap[20] = 0;
    let one_frame = |a: &mut FillCall| {
        (a.positions_len, a.mask_len, a.frames) = (93, 31, 1);
        fill_outputs(a, 93);
    };
    let one_missing = |a: &mut FillCall| {
        one_frame(a);
        a.mask = one_gap.as_ptr();
    };
    let spoil = |v: f32| {
        let mut bad = p.clone();
        bad[3 * (5 * 31 + 2) + 1] = v;
        bad
    };
    let (nan, inf, neg_inf) = (
        spoil(f32::NAN),
        spoil(f32::INFINITY),
        spoil(f32::NEG_INFINITY),
    );
    let mut net_nan = p.clone();
    net_nan[7] = f32::NAN;
    let mut hidden = p.clone();
    for (k, seen) in m.iter().enumerate() {
        if *seen == 0 {
            hidden[3 * k..3 * k + 3].copy_from_slice(&[f32::NAN, f32::INFINITY, -f32::INFINITY]);
        }
    }
    let nothing = vec![0u8; ml];
    let mut two = m.clone();
    two[40] = 2;
    let mut ff = m.clone();
    ff[41] = 255;
    // A point missing in every frame of a rig without parents: nothing to take it from.
    let p5 = first_points(&p, 5);
    let mut m5 = vec![1u8; 60 * 5];
    for f in 0..60 {
        m5[f * 5 + 4] = 0;
    }
    let five = |a: &mut FillCall, mask: &[u8]| {
        (a.positions, a.positions_len, a.mask, a.mask_len, a.points) =
            (p5.as_ptr(), p5.len(), mask.as_ptr(), 300, 5);
        fill_outputs(a, p5.len());
    };
    let all5 = vec![1u8; 300];
    let p32: Vec<f32> = p
        .chunks(93)
        .flat_map(|f| {
            let mut v = f.to_vec();
            v.extend_from_slice(&f[..3]);
            v
        })
        .collect();
    let all32 = vec![1u8; 60 * 32];
    let short_parents = [-1i32; 30];
    let mut cyc = [0i32; 31];
    cyc[0] = 1;
    cyc[1] = 0;
    let with = |f: fn(&mut FillOptions)| {
        let mut o = fo;
        f(&mut o);
        o
    };
    let m9 = with(|o| o.method = 9);
    let e5 = with(|o| o.edge = 5);
    let fps0 = with(|o| o.fps = 0.0);
    let fps_neg = with(|o| o.fps = -120.0);
    let fps_nan = with(|o| o.fps = f64::NAN);
    let fps_inf = with(|o| o.fps = f64::INFINITY);
    let no_max = with(|o| o.max_gap = usize::MAX);
    let spline = with(|o| o.method = 0);
    let mut raw = vec![0u8; pl * 4 + 4];
    let odd = unsafe { raw.as_mut_ptr().add(1) } as *const f32;
    // Empty and tiny arrays.
    #[rustfmt::skip]
    t.rows(&mut e, base, &mut |a, e| out.run(a, e), &[
        ("`mab_fill`: zero frames (empty arrays)", &|a| { (a.positions_len, a.mask_len, a.frames) = (0, 0, 0); fill_outputs(a, 0) }, BAD_SHAPE, ""),
        ("`mab_fill`: zero points", &|a| { (a.positions_len, a.mask_len, a.points, a.parents) = (0, 0, 0, short_parents.as_ptr()); fill_outputs(a, 0) }, BAD_SHAPE, ""),
        ("`mab_fill`: one frame, all observed", &one_frame, OK, ""),
    ]);
    assert_eq!(&out.positions[..93], &p[..93], "copied as it was");
    #[rustfmt::skip]
    t.rows(&mut e, base, &mut |a, e| out.run(a, e), &[
        ("`mab_fill`: one frame, one point missing (spline)", &one_missing, OK, ""),
    ]);
    assert_eq!(out.filled[20], 1);
    assert!(
        out.positions[60..63].iter().all(|v| v.is_finite()),
        "filled from its parent"
    );
    // Non-finite values.
    #[rustfmt::skip]
    t.rows(&mut e, base, &mut |a, e| out.run(a, e), &[
        ("`mab_fill`: one frame, one point missing (linear)", &|a| { one_missing(a); a.options = &linear }, OK, ""),
        ("`mab_fill`: one frame, one point missing (pca)", &|a| { one_missing(a); a.options = &pca }, OK, ""),
        ("`mab_fill`: one frame, one point missing (network)", &|a| { one_missing(a); networked(a) }, OK, ""),
        ("`mab_fill`: NaN in an observed entry", &|a| a.positions = nan.as_ptr(), INVALID_VALUE, "frame 5"),
        ("`mab_fill`: +Inf in an observed entry", &|a| a.positions = inf.as_ptr(), INVALID_VALUE, "frame 5"),
        ("`mab_fill`: -Inf in an observed entry", &|a| a.positions = neg_inf.as_ptr(), INVALID_VALUE, "frame 5"),
        ("`mab_fill`: NaN and Inf under the mask (not read)", &|a| a.positions = hidden.as_ptr(), OK, ""),
    ]);
    assert_eq!(
        &out.positions[..pl],
        &base_out[..],
        "garbage under the mask does not change the fill"
    );
    #[rustfmt::skip]
    t.rows(&mut e, base, &mut |a, e| out.run(a, e), &[
        ("`mab_fill` (network): NaN in an observed entry", &|a| { networked(a); a.positions = net_nan.as_ptr() }, INVALID_VALUE, ""),
        // Masks.
        ("`mab_fill` (spline): all-missing mask", &|a| (a.mask, a.options) = (nothing.as_ptr(), &spline), NOTHING_OBSERVED, ""),
        ("`mab_fill` (linear): all-missing mask", &|a| (a.mask, a.options) = (nothing.as_ptr(), &linear), NOTHING_OBSERVED, ""),
        ("`mab_fill` (pca): all-missing mask", &|a| (a.mask, a.options) = (nothing.as_ptr(), &pca), NOTHING_OBSERVED, ""),
        ("`mab_fill` (network): all-missing mask", &|a| { networked(a); a.mask = nothing.as_ptr() }, NOTHING_OBSERVED, ""),
        ("`mab_fill`: a mask value of 2", &|a| a.mask = two.as_ptr(), INVALID_VALUE, ""),
        ("`mab_fill`: a mask value of 255", &|a| a.mask = ff.as_ptr(), INVALID_VALUE, ""),
        ("`mab_fill`: a point missing in every frame, 5 points, no parents", &|a| five(a, &m5), INVALID_VALUE, ""),
        // Lengths that do not match.
        ("`mab_fill`: positions one element short", &|a| a.positions_len = pl - 1, BAD_SHAPE, ""),
        ("`mab_fill`: mask one element short", &|a| a.mask_len = ml - 1, BAD_SHAPE, ""),
        ("`mab_fill`: `frames` one more than the arrays hold", &|a| a.frames = 61, BAD_SHAPE, ""),
        ("`mab_fill`: outputs one point too long", &|a| fill_outputs(a, pl + 3), BAD_SHAPE, ""),
        ("`mab_fill`: 30 parents for 31 points", &|a| (a.parents, a.parents_len) = (short_parents.as_ptr(), 30), BAD_SHAPE, ""),
        ("`mab_fill`: `frames` = SIZE_MAX/2 (the product overflows)", &|a| a.frames = usize::MAX / 2, BAD_SHAPE, ""),
        ("`mab_fill`: `points` = SIZE_MAX/4", &|a| a.points = usize::MAX / 4, BAD_SHAPE, ""),
        ("`mab_fill`: parents that form a cycle", &|a| (a.parents, a.parents_len) = (cyc.as_ptr(), 31), INVALID_VALUE, ""),
        // Joint counts the model does not know.
        ("`mab_fill` (network, 31-joint model): 5 points", &|a| { networked(a); five(a, &all5) }, BAD_SHAPE, ""),
        ("`mab_fill` (network, 31-joint model): 32 points", &|a| {
            networked(a);
            (a.positions, a.positions_len, a.mask, a.mask_len, a.points) = (p32.as_ptr(), p32.len(), all32.as_ptr(), all32.len(), 32);
            fill_outputs(a, p32.len());
        }, BAD_SHAPE, ""),
        ("`mab_fill`: `MAB_METHOD_MAB` without a model", &|a| a.options = &net, MODEL_REQUIRED, ""),
        // Options.
        ("`mab_fill`: options with method 9", &|a| a.options = &m9, INVALID_VALUE, ""),
        ("`mab_fill`: options with edge 5", &|a| a.options = &e5, INVALID_VALUE, ""),
        ("`mab_fill`: options with fps 0", &|a| a.options = &fps0, INVALID_VALUE, ""),
        ("`mab_fill`: options with fps -120", &|a| a.options = &fps_neg, INVALID_VALUE, ""),
        ("`mab_fill`: options with fps NaN", &|a| a.options = &fps_nan, INVALID_VALUE, ""),
        ("`mab_fill`: options with fps +Inf", &|a| a.options = &fps_inf, INVALID_VALUE, ""),
        ("`mab_fill`: `max_gap` = SIZE_MAX", &|a| a.options = &no_max, OK, ""),
        // Misaligned input (and no confidence asked for).
        ("`mab_fill`: positions not aligned to 4 bytes", &|a| (a.positions, a.out_confidence, a.out_confidence_len) = (odd, null_mut(), 0), INVALID_VALUE, ""),
    ]);

    // Message buffers: a failing call (positions one short) with a 1-byte and a 0-byte one.
    let short = FillCall {
        positions_len: pl - 1,
        out_confidence: null_mut(),
        out_confidence_len: 0,
        ..base
    };
    let mut tiny = [0x55 as c_char; 1];
    let s = unsafe { short.call(tiny.as_mut_ptr(), 1) };
    assert_eq!(
        (s, tiny[0]),
        (BAD_SHAPE, 0),
        "a 1-byte buffer gets the NUL only"
    );
    t.note(
        "a failing call with `err_len` 1",
        "its status; `err[0]` = NUL",
        "",
    );
    let mut untouched = [0x55 as c_char; 8];
    let s = unsafe { short.call(untouched.as_mut_ptr(), 0) };
    assert_eq!(s, BAD_SHAPE);
    assert!(
        untouched.iter().all(|c| *c == 0x55),
        "err_len 0: nothing written"
    );
    t.note(
        "a failing call with `err_len` 0",
        "its status; `err` untouched",
        "",
    );

    detect_cases(&mut t, &mut e);
    repair_cases(&mut t, &mut e, model.0);
    skeleton_cases(&mut t, &mut e);
    rig_cases(&mut t, &mut e);
    trainer_cases(&mut t, &mut e, model.0);
    string_cases(&mut t, &mut e, model.0);
    t.finish();
}

/// Runs a held call whose handle goes to `*out`: one made is freed by `free`; a failing call
/// may leave none.
fn run_making<A: AbiCall>(a: A, out: *mut H, free: &str, e: &mut Err) -> Status {
    unsafe {
        *out = null_mut();
        let s = a.run(e);
        made(s, *out, free)
    }
}

fn detect_cases(t: &mut Table, e: &mut Err) {
    let o = detect_defaults();
    let p = positions(120);
    let mut h: H = null_mut();
    let out: *mut H = &mut h;
    let base = DetectCall::new(&p, 120, &o, out);
    let four = (93 * 4, 4);
    let mut nan = p.clone();
    nan[100] = f32::NAN;
    let mut inf = p.clone();
    inf[200] = f32::INFINITY;
    let nothing = vec![0u8; 120 * 31];
    let p5 = first_points(&p, 5);
    let five =
        |a: &mut DetectCall| (a.positions, a.positions_len, a.points) = (p5.as_ptr(), p5.len(), 5);
    let (far, short) = ([-1i32, 0, 1, 2, 9], [-1i32, 0, 1]);
    let frozen1 = DetectOptions {
        frozen_min_frames: 1,
        ..o
    };
    let spike_nan = DetectOptions {
        spike_threshold: f64::NAN,
        ..o
    };
    #[rustfmt::skip]
    t.rows(e, base, &mut |a, e| run_making(a, out, "mab_ranges_free", e), &[
        ("`mab_detect`: zero frames", &|a| (a.positions_len, a.frames) = (0, 0), BAD_SHAPE, ""),
        ("`mab_detect`: one frame", &|a| (a.positions_len, a.frames) = (93, 1), OK, ""),
        ("`mab_detect`: four frames (shorter than the spike stencil)", &|a| (a.positions_len, a.frames) = four, OK, ""),
        ("`mab_detect`: NaN in an observed entry", &|a| a.positions = nan.as_ptr(), INVALID_VALUE, ""),
        ("`mab_detect`: Inf in an observed entry", &|a| a.positions = inf.as_ptr(), INVALID_VALUE, ""),
        ("`mab_detect`: all-missing mask", &|a| (a.mask, a.mask_len) = (nothing.as_ptr(), nothing.len()), OK, ""),
        ("`mab_detect`: mask length 100 for 120 × 31", &|a| (a.mask, a.mask_len) = (nothing.as_ptr(), 100), BAD_SHAPE, ""),
        ("`mab_detect`: positions one point short", &|a| a.positions_len -= 3, BAD_SHAPE, ""),
        ("`mab_detect`: fps 0", &|a| a.fps = 0.0, INVALID_VALUE, ""),
        ("`mab_detect`: fps NaN", &|a| a.fps = f64::NAN, INVALID_VALUE, ""),
        ("`mab_detect`: 5 points and no parents", &five, NULL_ARGUMENT, ""),
        ("`mab_detect`: a parent index out of range", &|a| { five(a); (a.parents, a.parents_len) = (far.as_ptr(), 5) }, INVALID_VALUE, ""),
        ("`mab_detect`: 3 parents for 5 points", &|a| { five(a); (a.parents, a.parents_len) = (short.as_ptr(), 3) }, BAD_SHAPE, ""),
        ("`mab_detect`: `frozen_min_frames` 1", &|a| a.options = &frozen1, INVALID_VALUE, ""),
        ("`mab_detect`: `spike_threshold` NaN", &|a| a.options = &spike_nan, INVALID_VALUE, ""),
        ("`mab_detect`: `frames` = SIZE_MAX/2", &|a| a.frames = usize::MAX / 2, BAD_SHAPE, ""),
    ]);
    let get = f!(mab_ranges_get: fn(H, usize, *mut Range, *mut c_char, usize) -> Status);
    assert_ok(unsafe { base.run(e) }, e);
    let ranges = Owned(h, f!(mab_ranges_free: fn(H)));
    let mut r = Range::default();
    let s = unsafe { get(ranges.0, usize::MAX, &mut r, e.p(), e.len()) };
    t.expect("`mab_ranges_get`: index SIZE_MAX", BAD_SHAPE, s, e);
}

fn repair_cases(t: &mut Table, e: &mut Err, model: H) {
    let take = repair_take(90);
    let mask = repair_mask(&take);
    let ro = repair_defaults();
    let (r, tr) = (&take.rotations, &take.translations);
    let (j, frames) = (take.info.joints, take.info.frames);
    let mut h: H = null_mut();
    let out: *mut H = &mut h;
    let base = RepairCall {
        options: &ro,
        ..RepairCall::new(null_mut(), take.skel.0, r, tr, &mask, frames, &mut h)
    };
    let free = "mab_repair_result_free";
    assert_eq!(run_making(base, out, free, e), OK, "{}", e.text());
    let mut m1 = vec![1u8; j];
    m1[19] = 0;
    let mut nan = r.clone();
    nan[4 * (10 * j + 3)] = f32::NAN;
    let mut inf = tr.clone();
    inf[1] = f32::INFINITY;
    let mut zero = r.clone();
    zero[4 * (10 * j + 3)..4 * (10 * j + 4)].fill(0.0);
    let all = vec![0u8; mask.len()];
    let mut two = mask.clone();
    two[5] = 2;
    let net = RepairOptions {
        fill: FillOptions {
            method: 3,
            ..ro.fill
        },
        ..ro
    };
    let bad = RepairOptions {
        fill: FillOptions {
            fps: -1.0,
            ..ro.fill
        },
        ..ro
    };
    let networked = |a: &mut RepairCall| (a.model, a.options) = (model, &net);
    let short: Vec<i32> = (0..30).collect();
    let mut far: Vec<i32> = (0..31).collect();
    far[4] = 1000;
    let nowhere = [-1i32; 31];
    #[rustfmt::skip]
    t.rows(e, base, &mut |a, e| run_making(a, out, free, e), &[
        ("`mab_repair`: zero frames", &|a| (a.rotations_len, a.translations_len, a.mask_len, a.frames) = (0, 0, 0, 0), BAD_SHAPE, ""),
        ("`mab_repair`: one frame, one joint masked", &|a| (a.rotations_len, a.translations_len, a.mask, a.mask_len, a.frames) = (j * 4, 3, m1.as_ptr(), j, 1), OK, ""),
        ("`mab_repair`: NaN in a rotation", &|a| a.rotations = nan.as_ptr(), INVALID_VALUE, ""),
        ("`mab_repair`: Inf in a translation", &|a| a.translations = inf.as_ptr(), INVALID_VALUE, ""),
        ("`mab_repair`: a zero quaternion", &|a| a.rotations = zero.as_ptr(), INVALID_VALUE, ""),
        ("`mab_repair`: every joint masked in every frame", &|a| a.mask = all.as_ptr(), NOTHING_OBSERVED, ""),
        ("`mab_repair`: a mask value of 2", &|a| a.mask = two.as_ptr(), INVALID_VALUE, ""),
        ("`mab_repair`: rotations one joint short", &|a| a.rotations_len -= 4, BAD_SHAPE, ""),
        ("`mab_repair`: translations for one frame of 90", &|a| a.translations_len = 3, BAD_SHAPE, ""),
        ("`mab_repair`: mask one element short", &|a| a.mask_len -= 1, BAD_SHAPE, ""),
        ("`mab_repair`: `frames` = SIZE_MAX/3", &|a| a.frames = usize::MAX / 3, BAD_SHAPE, ""),
        ("`mab_repair`: `MAB_METHOD_MAB` without a model", &|a| a.options = &net, MODEL_REQUIRED, ""),
        ("`mab_repair` (network): a joint map of 30 for a 31-joint model", &|a| { networked(a); (a.joint_map, a.joint_map_len) = (short.as_ptr(), 30) }, BAD_SHAPE, ""),
        ("`mab_repair` (network): a joint map entry past the rig's points", &|a| { networked(a); (a.joint_map, a.joint_map_len) = (far.as_ptr(), 31) }, UNKNOWN_JOINT, ""),
        ("`mab_repair` (network): a caller joint map of all -1", &|a| { networked(a); (a.joint_map, a.joint_map_len) = (nowhere.as_ptr(), 31) }, UNKNOWN_JOINT, ""),
        ("`mab_repair`: fps -1", &|a| a.options = &bad, INVALID_VALUE, ""),
    ]);

    // A rig the model does not know: three joints named nothing like CMU's.
    let names = [c("a"), c("b"), c("c")];
    let ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
    let offsets = [0.0f32, 1.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.3, 0.0];
    let mut sk: H = null_mut();
    let s = unsafe { SkeletonCall::new(&ptrs, &[-1, 0, 1], &offsets, &mut sk).run(e) };
    assert_eq!(s, OK, "{}", e.text());
    let sk = Skel(sk);
    let r3: Vec<f32> = (0..30 * 3).flat_map(|_| [1.0f32, 0.0, 0.0, 0.0]).collect();
    let tr3 = vec![0f32; 30 * 3];
    let mut m3 = vec![1u8; 30 * 3];
    m3[10 * 3 + 2] = 0;
    let small = RepairCall {
        options: &ro,
        ..RepairCall::new(null_mut(), sk.0, &r3, &tr3, &m3, 30, &mut h)
    };
    assert_eq!(run_making(small, out, free, e), OK, "{}", e.text());
    #[rustfmt::skip]
    t.rows(e, small, &mut |a, e| run_making(a, out, free, e), &[
        ("`mab_repair` (network): a 3-joint rig the built-in maps do not know", &networked, UNKNOWN_JOINT, ""),
    ]);
    let map_fn = f!(mab_skeleton_map: fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status);
    let mut map = [7i32; 32];
    let mut map_of = |model: H, skel: &Skel, slots: usize, e: &mut Err| unsafe {
        map_fn(model, skel.0, map.as_mut_ptr(), slots, e.p(), e.len())
    };
    let s = map_of(model, &sk, 31, e);
    t.expect(
        "`mab_skeleton_map`: a 3-joint rig the built-in maps do not know",
        UNKNOWN_JOINT,
        s,
        e,
    );
    let s = map_of(model, &take.skel, 30, e);
    t.expect(
        "`mab_skeleton_map`: 30 slots for a 31-joint model",
        BAD_SHAPE,
        s,
        e,
    );
    let s = map_of(null_mut(), &take.skel, 32, e);
    t.expect("`mab_skeleton_map` (CMU joints): 32 slots", BAD_SHAPE, s, e);
    assert!(map.iter().all(|m| *m == 7), "nothing written on failure");
}

/// `mab_skeleton_positions` and `mab_detect_poses` on CMU 02_01's arrays, bent out of shape.
fn rig_cases(t: &mut Table, e: &mut Err) {
    let take = repair_take(60);
    let (frames, joints) = (take.info.frames, take.info.joints);
    let (r, tr) = (&take.rotations, &take.translations);
    let n = frames * 31 * 3;
    let mut out = vec![7f32; n];
    let positions = PositionsCall::new(take.skel.0, r, tr, frames, &mut out);
    let mut zero = r.clone();
    zero[(10 * joints + 5) * 4..(10 * joints + 6) * 4].fill(0.0);
    let mut inf = tr.clone();
    inf[3 * 20 + 1] = f32::INFINITY;
    let one = |a: &mut PositionsCall| {
        (
            a.rotations_len,
            a.translations_len,
            a.frames,
            a.out_positions_len,
        ) = (joints * 4, 3, 1, 93)
    };
    #[rustfmt::skip]
    t.rows(e, positions, &mut |a, e| {
        out.fill(7.0);
        let s = unsafe { a.run(e) };
        assert!(s == OK || out.iter().all(|v| *v == 7.0), "outputs written on failure");
        s
    }, &[
        ("`mab_skeleton_positions`: zero frames", &|a| (a.rotations_len, a.translations_len, a.frames, a.out_positions_len) = (0, 0, 0, 0), BAD_SHAPE, ""),
        ("`mab_skeleton_positions`: one frame", &one, OK, ""),
        ("`mab_skeleton_positions`: rotations one joint short", &|a| a.rotations_len -= 4, BAD_SHAPE, ""),
        ("`mab_skeleton_positions`: `out_positions` one point short", &|a| a.out_positions_len -= 3, BAD_SHAPE, ""),
        ("`mab_skeleton_positions`: a zero quaternion", &|a| a.rotations = zero.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_positions`: Inf in a translation", &|a| a.translations = inf.as_ptr(), INVALID_VALUE, ""),
    ]);

    let o = detect_defaults();
    let mut h: H = null_mut();
    let ranges: *mut H = &mut h;
    let detect = DetectPosesCall {
        options: &o,
        ..DetectPosesCall::new(take.skel.0, r, tr, frames, 120.0, &mut h)
    };
    let keyed = vec![1u8; frames * joints];
    let mut two = keyed.clone();
    two[3 * joints + 7] = 2;
    let none = vec![0u8; frames * joints];
    let bad = DetectOptions {
        frozen_min_frames: 1,
        ..o
    };
    let mut nan = r.clone();
    nan[(4 * joints + 2) * 4 + 1] = f32::NAN;
    #[rustfmt::skip]
    t.rows(e, detect, &mut |a, e| run_making(a, ranges, "mab_ranges_free", e), &[
        ("`mab_detect_poses`: zero frames", &|a| (a.rotations_len, a.translations_len, a.frames) = (0, 0, 0), BAD_SHAPE, ""),
        ("`mab_detect_poses`: one frame", &|a| (a.rotations_len, a.translations_len, a.frames) = (joints * 4, 3, 1), OK, ""),
        ("`mab_detect_poses`: `keyed` one entry short", &|a| (a.keyed, a.keyed_len) = (keyed.as_ptr(), keyed.len() - 1), BAD_SHAPE, ""),
        ("`mab_detect_poses`: a `keyed` value of 2", &|a| (a.keyed, a.keyed_len) = (two.as_ptr(), two.len()), INVALID_VALUE, ""),
        ("`mab_detect_poses`: no joint keyed anywhere", &|a| (a.keyed, a.keyed_len) = (none.as_ptr(), none.len()), OK, ""),
        ("`mab_detect_poses`: fps 0", &|a| a.fps = 0.0, INVALID_VALUE, ""),
        ("`mab_detect_poses`: `frozen_min_frames` 1", &|a| a.options = &bad, INVALID_VALUE, ""),
        ("`mab_detect_poses`: NaN in a rotation", &|a| a.rotations = nan.as_ptr(), INVALID_VALUE, ""),
    ]);
}

fn skeleton_cases(t: &mut Table, e: &mut Err) {
    let leg = Leg::new();
    let legs = leg.name_ptrs();
    // Names as C arrays: byte strings with their NUL.
    let owned =
        |names: &[&[u8]]| -> Vec<Vec<u8>> { names.iter().map(|n| [*n, b"\0"].concat()).collect() };
    let ptrs = |names: &[Vec<u8>]| -> Vec<*const c_char> {
        names.iter().map(|n| n.as_ptr() as *const c_char).collect()
    };
    let (twice, empty, not_utf8) = (
        owned(&[b"hips", b"hips", b"shin"]),
        owned(&[b"hips", b"", b"shin"]),
        owned(&[b"hips", b"\xff\xfe", b"shin"]),
    );
    let (twice, empty, not_utf8) = (ptrs(&twice), ptrs(&empty), ptrs(&not_utf8));
    let mut h: H = null_mut();
    let out: *mut H = &mut h;
    let base = SkeletonCall::new(&legs, &leg.parents, &leg.offsets, &mut h);
    let free = "mab_skeleton_free";
    assert_eq!(run_making(base, out, free, e), OK, "{}", e.text());
    let mut nan = leg.offsets;
    nan[4] = f32::NAN;
    let rots = [
        1.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
    ];
    let (after, rooted, minus7) = ([-1i32, 2, 1], [0i32, 0, 1], [-1i32, 0, -7]);
    #[rustfmt::skip]
    t.rows(e, base, &mut |a, e| run_making(a, out, free, e), &[
        ("`mab_skeleton_new`: zero joints", &|a| (a.joints, a.parents_len, a.offsets_len) = (0, 0, 0), BAD_SHAPE, ""),
        ("`mab_skeleton_new`: one joint", &|a| (a.joints, a.parents_len, a.offsets_len) = (1, 1, 3), OK, ""),
        ("`mab_skeleton_new`: a repeated name", &|a| a.names = twice.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: an empty name", &|a| a.names = empty.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: a name that is not UTF-8", &|a| a.names = not_utf8.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: a parent after its child", &|a| a.parents = after.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: a root whose parent is not -1", &|a| a.parents = rooted.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: parent -7", &|a| a.parents = minus7.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: NaN in an offset", &|a| a.offsets = nan.as_ptr(), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: a zero rest quaternion", &|a| (a.rest_orientations, a.rest_orientations_len) = (rots.as_ptr(), 12), INVALID_VALUE, ""),
        ("`mab_skeleton_new`: offsets one element short", &|a| a.offsets_len = 8, BAD_SHAPE, ""),
        ("`mab_skeleton_new`: 2 parents for 3 joints", &|a| a.parents_len = 2, BAD_SHAPE, ""),
        ("`mab_skeleton_new`: rest orientations for 2 of 3 joints", &|a| (a.rest_orientations, a.rest_orientations_len) = (rots.as_ptr(), 8), BAD_SHAPE, ""),
    ]);
}

fn trainer_cases(t: &mut Table, e: &mut Err, model: H) {
    let o = quick_train(1, 1);
    let tr = trainer(model, &o);
    let p = positions(100);
    let v = vec![1u8; 100 * 31];
    let clip = AddClipCall::new(tr.0, &p, &v, 100);
    let mut nan = p.clone();
    nan[50] = f32::NAN;
    let none = vec![0u8; v.len()];
    let p5 = first_points(&p, 5);
    #[rustfmt::skip]
    t.rows(e, clip, &mut |a, e| unsafe { a.run(e) }, &[
        ("`mab_trainer_add_clip`: zero frames", &|a| (a.positions_len, a.mask_len, a.frames) = (0, 0, 0), BAD_SHAPE, ""),
        ("`mab_trainer_add_clip`: one frame (kept, too short to use)", &|a| (a.positions_len, a.mask_len, a.frames) = (93, 31, 1), OK, ""),
        ("`mab_trainer_add_clip`: NaN in a valid entry", &|a| a.positions = nan.as_ptr(), INVALID_VALUE, ""),
        ("`mab_trainer_add_clip`: all-missing mask", &|a| a.mask = none.as_ptr(), NOTHING_OBSERVED, ""),
        ("`mab_trainer_add_clip`: mask for 99 of 100 frames", &|a| a.mask_len -= 31, BAD_SHAPE, ""),
        ("`mab_trainer_add_clip`: 5 joints for a 31-joint trainer", &|a| (a.positions, a.positions_len, a.mask_len) = (p5.as_ptr(), p5.len(), 500), BAD_SHAPE, ""),
        ("`mab_trainer_add_clip`: fps +Inf", &|a| a.fps = f64::INFINITY, INVALID_VALUE, ""),
        ("`mab_trainer_add_clip`: `frames` = SIZE_MAX/2", &|a| a.frames = usize::MAX / 2, BAD_SHAPE, ""),
    ]);

    // Trainers that cannot be made, or have nothing to train on.
    let mut h: H = null_mut();
    let out: *mut H = &mut h;
    let names = [c("a"), c("b")];
    let ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
    let (root, two) = ([-1i32], [-1i32, 0]);
    let ln = [c("a"), c("b"), c("b"), c("nohead"), c("b"), c("b")];
    let layout = layout_names(&ln);
    let new_set = |a: &mut TrainerCall, joints: usize, parents: &[i32]| {
        (a.joint_names, a.joints, a.parents, a.parents_len) =
            (ptrs.as_ptr(), joints, parents.as_ptr(), parents.len());
    };
    let with = |f: fn(&mut TrainOptions)| {
        let mut bad = o;
        f(&mut bad);
        bad
    };
    let epochs0 = with(|o| o.epochs = 0);
    let batch0 = with(|o| o.batch = 0);
    let rate_neg = with(|o| o.learning_rate = -1.0);
    let rate_nan = with(|o| o.learning_rate = f64::NAN);
    let lambda = with(|o| o.lambda = 1.5);
    let free = "mab_trainer_free";
    #[rustfmt::skip]
    t.rows(e, TrainerCall::new(model, &o, &mut h), &mut |a, e| run_making(a, out, free, e), &[
        ("`mab_trainer_new`: a joint set of zero joints", &|a| { new_set(a, 0, &root); a.parents_len = 0 }, BAD_SHAPE, ""),
        ("`mab_trainer_new`: 1 parent for 2 joints", &|a| new_set(a, 2, &root), BAD_SHAPE, ""),
        ("`mab_trainer_new`: a new 2-joint set without a layout", &|a| new_set(a, 2, &two), NULL_ARGUMENT, ""),
        ("`mab_trainer_new`: a layout naming a joint the set lacks", &|a| { new_set(a, 2, &two); a.layout = &layout }, UNKNOWN_JOINT, ""),
        ("`mab_trainer_new`: epochs 0", &|a| a.options = &epochs0, INVALID_VALUE, ""),
        ("`mab_trainer_new`: batch 0", &|a| a.options = &batch0, INVALID_VALUE, ""),
        ("`mab_trainer_new`: learning rate -1", &|a| a.options = &rate_neg, INVALID_VALUE, ""),
        ("`mab_trainer_new`: learning rate NaN", &|a| a.options = &rate_nan, INVALID_VALUE, ""),
        ("`mab_trainer_new`: lambda 1.5", &|a| a.options = &lambda, INVALID_VALUE, ""),
    ]);
    assert_ok(unsafe { TrainerCall::new(model, &o, &mut h).run(e) }, e);
    let empty = Owned(h, f!(mab_trainer_free: fn(H)));
    let mut trained: H = null_mut();
    let run = RunCall::new(empty.0, None, null_mut(), &mut trained);
    let s = unsafe { run.run(e) };
    t.expect("`mab_trainer_run`: no clips", NOTHING_OBSERVED, s, e);
    let short = positions(20);
    assert_ok(
        unsafe { AddClipCall::new(empty.0, &short, &v[..20 * 31], 20).run(e) },
        e,
    );
    let s = unsafe { run.run(e) };
    t.expect(
        "`mab_trainer_run`: only a 20-frame clip (shorter than the 32-frame window)",
        NOTHING_OBSERVED,
        s,
        e,
    );
    assert!(trained.is_null());
}

abi_calls! {
    /// The arguments of one `mab_model_joint_name`.
    JointNameCall = mab_model_joint_name {
        model: H, index: usize,
        buf: *mut c_char, buf_len: usize,
        out_len: *mut usize,
    }
}

fn string_cases(t: &mut Table, e: &mut Err, model: H) {
    let mut len = 0usize;
    let mut buf = [0x55 as c_char; 8];
    let query = JointNameCall {
        model,
        index: 0,
        buf: null_mut(),
        buf_len: 0,
        out_len: &mut len,
    };
    let mut run = |a: JointNameCall, e: &mut Err| unsafe { a.run(e) };
    #[rustfmt::skip]
    t.rows(e, query, &mut run, &[
        ("`mab_model_joint_name`: `buf` NULL, `buf_len` 0 (length query)", &|_| {}, OK, ""),
    ]);
    assert_eq!(len, 4, "root");
    let bp = buf.as_mut_ptr();
    #[rustfmt::skip]
    t.rows(e, query, &mut run, &[
        ("`mab_model_joint_name`: a buffer one byte short of the NUL", &|a| (a.buf, a.buf_len) = (bp, 4), BUFFER_TOO_SMALL, ""),
    ]);
    assert!(buf.iter().all(|b| *b == 0x55), "nothing written");
    #[rustfmt::skip]
    t.rows(e, query, &mut run, &[
        ("`mab_model_joint_name`: `buf` and `out_len` both NULL", &|a| a.out_len = null_mut(), NULL_ARGUMENT, ""),
        ("`mab_model_joint_name`: index 31 of 31", &|a| (a.index, a.buf, a.buf_len, a.out_len) = (31, bp, 8, null_mut()), UNKNOWN_JOINT, ""),
        ("`mab_model_joint_name`: index SIZE_MAX", &|a| (a.index, a.buf, a.buf_len, a.out_len) = (usize::MAX, bp, 8, null_mut()), UNKNOWN_JOINT, ""),
    ]);
    let parents = f!(mab_model_parents: fn(H, *mut i32, usize, *mut c_char, usize) -> Status);
    let mut p = [0i32; 32];
    let s = unsafe { parents(model, p.as_mut_ptr(), 32, e.p(), e.len()) };
    t.expect(
        "`mab_model_parents`: 32 slots for 31 joints",
        BAD_SHAPE,
        s,
        e,
    );
    let save = f!(mab_model_save: fn(H, *const c_char, *mut c_char, usize) -> Status);
    let dir = cpath(scratch());
    let s = unsafe { save(model, dir.as_ptr(), e.p(), e.len()) };
    t.expect("`mab_model_save`: the path is a folder", IO, s, e);
    let bad = [0xffu8 as c_char, 0];
    let s = unsafe { save(model, bad.as_ptr(), e.p(), e.len()) };
    t.expect(
        "`mab_model_save`: a path that is not UTF-8",
        INVALID_VALUE,
        s,
        e,
    );
}

// ---------------------------------------------------------------------------------------------
// Mocap files: missing, empty, truncated, damaged.

fn read_status(path: &Path, asf: Option<&Path>, e: &mut Err) -> Status {
    let read =
        f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status);
    let p = cpath(path);
    let a = asf.map(cpath);
    let mut h: H = null_mut();
    let s = unsafe {
        read(
            p.as_ptr(),
            a.as_ref().map_or(null(), |a| a.as_ptr()),
            &mut h,
            e.p(),
            e.len(),
        )
    };
    if s == OK {
        unsafe { f!(mab_motion_free: fn(H))(h) };
    } else {
        assert!(h.is_null(), "no motion on failure");
    }
    s
}

/// Byte offsets of the places a BVH file can be cut: inside each part of its structure.
fn bvh_cuts(text: &str) -> Vec<(&'static str, usize)> {
    let at = |needle: &str| text.find(needle).unwrap_or_else(|| panic!("{needle}"));
    let motion = at("MOTION");
    let frames = at("Frames:");
    let frame_time = at("Frame Time:");
    let first = frame_time + text[frame_time..].find('\n').unwrap() + 1;
    let second = first + text[first..].find('\n').unwrap() + 1;
    let last = text.trim_end().rfind('\n').unwrap() + 1;
    vec![
        ("in the word HIERARCHY", 4),
        ("inside the ROOT's OFFSET line", at("OFFSET") + 9),
        ("inside a CHANNELS line", at("CHANNELS") + 12),
        ("between two joints", at("JOINT")),
        ("before MOTION", motion),
        ("after MOTION", motion + 7),
        ("inside `Frames:`", frames + 4),
        ("before `Frame Time:`", frame_time),
        ("after `Frame Time:`, before any frame", first),
        (
            "in the middle of the first frame",
            first + (second - first) / 2,
        ),
        ("after the first of many frames", second),
        (
            "in the middle of the last frame",
            text.len() - (text.len() - last) / 2,
        ),
    ]
}

#[test]
fn small_mocap_files() {
    let mut t = Table::new("files", "Mocap files");
    let mut e = Err::new();
    let dir = scratch().join("files");
    std::fs::create_dir_all(dir.join("folder.bvh")).unwrap();
    // Each case: the file read (written first with the given bytes, else as it is), the
    // `.asf` named with it, the status.
    type FileCase = (String, String, Option<Vec<u8>>, Option<PathBuf>, Status);
    let mut cases: Vec<FileCase> = vec![
        (
            "a file that does not exist".into(),
            "missing.bvh".into(),
            None,
            None,
            IO,
        ),
        (
            "a folder named `.bvh`".into(),
            "folder.bvh".into(),
            None,
            None,
            IO,
        ),
        (
            "an empty `.bvh`".into(),
            "empty.bvh".into(),
            Some(vec![]),
            None,
            PARSE,
        ),
        (
            "4 KiB of binary bytes named `.bvh`".into(),
            "binary.bvh".into(),
            Some((0..=255u8).cycle().take(4096).collect()),
            None,
            PARSE,
        ),
        (
            "a `.txt` file (neither BVH nor AMC)".into(),
            "take.txt".into(),
            Some(b"HIERARCHY\n".to_vec()),
            None,
            INVALID_VALUE,
        ),
    ];

    // A real BVH take cut inside every part of its structure.
    let bvh_path = data().join("cmu/bvh/131_01.bvh");
    let text = std::fs::read_to_string(&bvh_path).unwrap();
    // Only its first 20 frames, so that every cut is quick to parse.
    let head_end = text.find("Frame Time:").unwrap();
    let body_start = head_end + text[head_end..].find('\n').unwrap() + 1;
    let frames: Vec<&str> = text[body_start..].lines().take(20).collect();
    let short = format!(
        "{}{}\n",
        text[..body_start].replacen(
            &text[text.find("Frames:").unwrap()..head_end],
            "Frames: 20\n",
            1
        ),
        frames.join("\n")
    );
    let whole = dir.join("whole.bvh");
    std::fs::write(&whole, &short).unwrap();
    assert_eq!(read_status(&whole, None, &mut e), OK, "{}", e.text());
    let bvh = |case: String, name: &str, bytes: &[u8], want| {
        (case, name.to_string(), Some(bytes.to_vec()), None, want)
    };
    for (what, cut) in bvh_cuts(&short) {
        let case = format!("CMU 131_01 (20 frames) cut {what}");
        cases.push(bvh(case, "cut.bvh", &short.as_bytes()[..cut], PARSE));
    }
    // A cut inside the last number leaves a shorter number: a valid file no reader can tell
    // from the whole one.
    cases.push(bvh(
        "CMU 131_01 (20 frames) cut one byte before the end (inside the last number)".into(),
        "cut.bvh",
        &short.as_bytes()[..short.len() - 2],
        OK,
    ));
    for (frames, name) in [(21, "more.bvh"), (19, "fewer.bvh")] {
        let case = format!("`Frames: {frames}` over 20 frame lines");
        let bytes = short.replace("Frames: 20", &format!("Frames: {frames}"));
        cases.push(bvh(case, name, bytes.as_bytes(), PARSE));
    }
    for word in ["nan", "inf", "1e400"] {
        let mut lines: Vec<String> = short.lines().map(String::from).collect();
        let n = lines.len();
        let mut vals: Vec<String> = lines[n - 5].split_whitespace().map(String::from).collect();
        vals[4] = word.into();
        lines[n - 5] = vals.join(" ");
        let case = format!("a channel value `{word}` in frame 16");
        let name = format!("{word}.bvh");
        cases.push(bvh(
            case,
            &name,
            (lines.join("\n") + "\n").as_bytes(),
            PARSE,
        ));
    }
    let ft = &short[short.find("Frame Time:").unwrap()..body_start];
    let zero_time = short.replacen(ft, "Frame Time: 0\n", 1);
    cases.push(bvh(
        "`Frame Time: 0`".into(),
        "zero_time.bvh",
        zero_time.as_bytes(),
        PARSE,
    ));

    // ASF/AMC.
    let asf = data().join("cmu/subjects/02/02.asf");
    let asf_text = std::fs::read_to_string(&asf).unwrap();
    let amc_text = std::fs::read_to_string(amc_path()).unwrap();
    let cut_asf = dir.join("cut.asf");
    std::fs::write(&cut_asf, &asf_text[..asf_text.find(":hierarchy").unwrap()]).unwrap();
    let frame3 = amc_text
        .find("\n3\r\n")
        .or_else(|| amc_text.find("\n3\n"))
        .unwrap()
        + 1;
    let line = amc_text.lines().find(|l| l.starts_with("lfemur")).unwrap();
    let amc = |case: &str, name: &str, bytes: Option<String>, asf: Option<&Path>, want| {
        let bytes = bytes.map(String::into_bytes);
        (
            case.to_string(),
            name.to_string(),
            bytes,
            asf.map(Path::to_path_buf),
            want,
        )
    };
    #[rustfmt::skip]
    cases.extend([
        amc("CMU 02.asf cut before `:hierarchy`", "02_01.amc", Some(amc_text.clone()), Some(&cut_asf), PARSE),
        amc("an `.amc` without its `.asf` beside it", "02_01.amc", None, None, INVALID_VALUE),
        amc("CMU 02_01.amc cut inside frame 3", "cut.amc", Some(amc_text[..frame3 + 40].to_string()), Some(&asf), PARSE),
        amc("an `.amc` naming a bone the `.asf` lacks", "unknown.amc", Some(amc_text.replacen("lfemur", "lfemurx", 1)), Some(&asf), PARSE),
        amc("an `.amc` angle `NaN`", "nan.amc", Some(amc_text.replacen(line, "lfemur NaN 0 0", 1)), Some(&asf), PARSE),
    ]);
    for (case, name, bytes, asf, want) in cases {
        let path = dir.join(name);
        if let Some(b) = bytes {
            std::fs::write(&path, b).unwrap();
        }
        let s = read_status(&path, asf.as_deref(), &mut e);
        t.expect(case, want, s, &e);
    }
    t.finish();
}

// ---------------------------------------------------------------------------------------------
// Model files: truncated at every structural boundary, bit-flipped, padded, forged.

/// xorshift64*: a fixed stream of positions for the bit flips (the same on every machine).
struct Xs(u64);

impl Xs {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
}

/// Loads `bytes`, frees a model if one came back, returns the status and message.
fn load_status(bytes: &[u8], e: &mut Err) -> Status {
    let (s, h) = load_bytes(bytes, e);
    if s == OK {
        unsafe { model_free()(h) };
    } else {
        assert!(h.is_null(), "no model on failure");
    }
    s
}

/// Every truncation class and many single-bit flips of `bytes` (a valid model file) are
/// `MAB_STATUS_CORRUPT_MODEL`; returns (truncations, flips) tried.
fn damage_everywhere(bytes: &[u8], flips: usize) -> (usize, usize) {
    let mut e = Err::new();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header_end = 8 + n;
    let mut lengths: Vec<usize> = (0..=(header_end + 64).min(bytes.len() - 1)).collect();
    // About 2,000 lengths through the tensor data whatever the model's size: each load copies
    // the bytes, and the default model is megabytes.
    let step = ((bytes.len() - header_end) / 2000).max(1);
    lengths.extend((header_end + 65..bytes.len()).step_by(step));
    lengths.push(bytes.len() - 1);
    for &len in &lengths {
        let s = load_status(&bytes[..len], &mut e);
        assert_eq!(
            s,
            CORRUPT_MODEL,
            "cut to {len} of {} bytes: {}",
            bytes.len(),
            e.text()
        );
    }
    let mut rng = Xs(0x9e37_79b9_7f4a_7c15);
    let mut damaged = bytes.to_vec();
    let mut positions: Vec<(usize, u8)> = (0..64).map(|b| (b / 8, (b % 8) as u8)).collect();
    positions
        .extend((0..flips / 2).map(|_| (8 + (rng.next() as usize) % n, (rng.next() % 8) as u8)));
    positions.extend((0..flips / 2).map(|_| {
        (
            header_end + (rng.next() as usize) % (bytes.len() - header_end),
            (rng.next() % 8) as u8,
        )
    }));
    for &(at, bit) in &positions {
        damaged[at] ^= 1 << bit;
        let s = load_status(&damaged, &mut e);
        assert_eq!(
            s,
            CORRUPT_MODEL,
            "bit {bit} of byte {at} flipped: {}",
            e.text()
        );
        damaged[at] ^= 1 << bit;
    }
    (lengths.len(), positions.len())
}

#[test]
fn small_model_files() {
    let mut t = Table::new("models", "Model files");
    let mut e = Err::new();
    let bytes = tiny_model_bytes();
    assert_eq!(load_status(bytes, &mut e), OK, "{}", e.text());
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header_end = 8 + n;
    let classes: [(&str, usize); 10] = [
        ("0 bytes (empty)", 0),
        ("1 byte (inside the 8-byte header length)", 1),
        ("7 bytes (the header length short by one)", 7),
        ("8 bytes (the header length only)", 8),
        ("9 bytes (one byte of the JSON header)", 9),
        ("half the JSON header", 8 + n / 2),
        ("the JSON header short by one byte", header_end - 1),
        ("exactly the header, no tensor data", header_end),
        (
            "half the tensor data",
            header_end + (bytes.len() - header_end) / 2,
        ),
        ("the whole file short by one byte", bytes.len() - 1),
    ];
    for (what, len) in classes {
        let s = load_status(&bytes[..len], &mut e);
        t.expect(
            format!("`mab_model_load_bytes`: the tiny model cut to {what}"),
            CORRUPT_MODEL,
            s,
            &e,
        );
    }
    let flips = if std::env::var_os("MAB_HOSTILE_QUICK").is_some() {
        200
    } else {
        2000
    };
    let (cuts, flipped) = damage_everywhere(bytes, flips);
    assert!(cuts > header_end && flipped >= 64 + flips);
    t.note(
        "`mab_model_load_bytes`: the tiny model cut to every length up to 64 bytes past its \
         header, then about 2,000 evenly spaced lengths to the end",
        "`MAB_STATUS_CORRUPT_MODEL` (each)",
        "",
    );
    t.note(
        "`mab_model_load_bytes`: each of the 64 bits of the header length flipped, then \
         single-bit flips at seeded places, half in the JSON header, half in the tensor data \
         (2,000 in all; 200 with `MAB_HOSTILE_QUICK`)",
        "`MAB_STATUS_CORRUPT_MODEL` (each)",
        "",
    );
    // Representative messages for the three regions, and files that are no model at all.
    let changed = |f: &dyn Fn(&mut Vec<u8>)| {
        let mut v = bytes.to_vec();
        f(&mut v);
        v
    };
    let bare = {
        let json = b"{}      ";
        let mut v = (json.len() as u64).to_le_bytes().to_vec();
        v.extend_from_slice(json);
        v
    };
    // A forged file that passes the container and checksum checks: a NaN weight, planted in
    // the bytes (saving refuses one) and sealed with a recomputed checksum. The first tensor's
    // data starts right after the header. 0x7fc00000 little-endian is an f32 NaN, and read as
    // two f16 values its second one is a NaN too.
    let forged =
        changed(&|v| v[header_end..header_end + 4].copy_from_slice(&[0x00, 0x00, 0xc0, 0x7f]));
    let forged = mab_model::modelfile::reseal(&forged).unwrap();
    #[rustfmt::skip]
    let damaged: [(&str, Vec<u8>); 7] = [
        ("the top bit of the header length set (a 2⁶³-byte header)", changed(&|v| v[7] ^= 0x80)),
        ("bit 0 of tensor data byte 100 flipped", changed(&|v| v[header_end + 100] ^= 0x01)),
        ("16 zero bytes appended", changed(&|v| v.extend_from_slice(&[0u8; 16]))),
        ("a header length 4× the file", changed(&|v| v[..8].copy_from_slice(&(bytes.len() as u64 * 4).to_le_bytes()))),
        ("a JSON object, no container", b"{\"__metadata__\":{}}".to_vec()),
        ("a valid safetensors file with no tensors nor metadata", bare),
        ("a NaN weight under a valid checksum", forged),
    ];
    for (what, bytes) in damaged {
        let s = load_status(&bytes, &mut e);
        t.expect(
            format!("`mab_model_load_bytes`: {what}"),
            CORRUPT_MODEL,
            s,
            &e,
        );
    }

    // Files on disk.
    let load_file =
        f!(mab_model_load_file: fn(*const c_char, *mut H, *mut c_char, usize) -> Status);
    let cut = scratch().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let files: [(&str, &Path, Status); 4] = [
        ("a third of the tiny model", &cut, CORRUPT_MODEL),
        ("no such file", &scratch().join("absent.safetensors"), IO),
        ("a folder", scratch(), IO),
        ("a mocap file", &amc_path(), CORRUPT_MODEL),
    ];
    for (what, path, want) in files {
        let mut h: H = null_mut();
        let s = unsafe { load_file(cpath(path).as_ptr(), &mut h, e.p(), e.len()) };
        t.expect(
            format!("`mab_model_load_file`: {what}"),
            want,
            made(s, h, "mab_model_free"),
            &e,
        );
    }

    // The default model, once one is embedded, survives the same damage (not in the table: the
    // table must not depend on the build).
    let mut h: H = null_mut();
    let s = unsafe {
        f!(mab_model_load_default: fn(*mut H, *mut c_char, usize) -> Status)(&mut h, e.p(), e.len())
    };
    match s {
        OK => {
            let m = Owned(h, model_free());
            let p = scratch().join("default.safetensors");
            let save = f!(mab_model_save: fn(H, *const c_char, *mut c_char, usize) -> Status);
            assert_eq!(
                unsafe { save(m.0, cpath(&p).as_ptr(), e.p(), e.len()) },
                OK,
                "{}",
                e.text()
            );
            let default_bytes = std::fs::read(&p).unwrap();
            let (cuts, flips) = damage_everywhere(&default_bytes, 200);
            eprintln!("default model: {cuts} truncations, {flips} bit flips, all CORRUPT_MODEL");
        }
        NO_DEFAULT_MODEL => eprintln!("no default model embedded: its damage cases are skipped"),
        s => panic!("mab_model_load_default: {} {}", status_name(s), e.text()),
    }
    t.finish();
}

// ---------------------------------------------------------------------------------------------
// Fine-tunes cancelled at every stage

/// What the progress callback saw, and when it says stop.
struct Stop {
    at: (usize, usize),
    seen: Vec<(usize, usize)>,
}

unsafe extern "C" fn stop_at(user: *mut c_void, epoch: usize, step: usize, loss: f64) -> bool {
    let s = unsafe { &mut *(user as *mut Stop) };
    assert!(loss.is_finite());
    s.seen.push((epoch, step));
    (epoch, step) != s.at
}

/// Runs `trainer`, its progress told to stop at (epoch, step) `at`, the model into `out`: the
/// status and what the callback saw.
fn run_stopping(trainer: H, at: (usize, usize), out: &mut H, e: &mut Err) -> (Status, Stop) {
    let mut stop = Stop {
        at,
        seen: Vec::new(),
    };
    let user = &mut stop as *mut Stop as *mut c_void;
    let s = unsafe { RunCall::new(trainer, Some(stop_at), user, out).run(e) };
    (s, stop)
}

fn saved_bytes(model: H, name: &str) -> Vec<u8> {
    let save = f!(mab_model_save: fn(H, *const c_char, *mut c_char, usize) -> Status);
    let p = scratch().join(name);
    let mut e = Err::new();
    assert_eq!(
        unsafe { save(model, cpath(&p).as_ptr(), e.p(), e.len()) },
        OK,
        "{}",
        e.text()
    );
    std::fs::read(&p).unwrap()
}

/// The plain network fill of a fixed gap: what a model does, bit for bit.
fn network_fill(model: H) -> Vec<u32> {
    let p = positions(120);
    let m = gap_mask(120, 31);
    let o = FillOptions {
        method: 3,
        ..fill_defaults()
    };
    let mut out = FillOut::new(120, 31);
    let call = out.call(model, &p, &m, 120, &o);
    let mut e = Err::new();
    assert_eq!(out.run(call, &mut e), OK, "{}", e.text());
    bits(&out.positions[..p.len()])
}

#[test]
fn small_fine_tune_cancelled() {
    let mut t = Table::new("cancel", "Fine-tunes cancelled at every stage");
    let source = tiny_model();
    let before = saved_bytes(source.0, "source-before.safetensors");
    let fill_before = network_fill(source.0);
    // Two epochs of three steps: every stage of a run is a step number.
    let o = quick_train(2, 3);
    let tr = trainer(source.0, &o);
    let mut e = Err::new();
    // A finished run first, for comparison with the runs after cancelled ones.
    let mut out: H = null_mut();
    let (s, all) = run_stopping(tr.0, (9, 9), &mut out, &mut e);
    assert_eq!(s, OK, "{}", e.text());
    assert_eq!(
        all.seen,
        [(0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3)],
        "two epochs of three steps"
    );
    let first = Owned(out, model_free());
    let fill_first = network_fill(first.0);
    assert_ne!(fill_first, fill_before, "training moved the weights");
    let stages = [
        (
            "at the first callback (after step 1 of epoch 1: the earliest a callback can stop)",
            (0, 1),
            1,
        ),
        ("mid-epoch (step 2 of 3, epoch 1)", (0, 2), 2),
        ("at the end of epoch 1 (step 3 of 3)", (0, 3), 3),
        ("at the first step of epoch 2", (1, 1), 4),
        ("at the last step of the run (step 3 of epoch 2)", (1, 3), 6),
    ];
    for (what, at, calls) in stages {
        // A caller's value in `out`: it must survive the cancelled run.
        let sentinel = 0x5eed as H;
        let mut out: H = sentinel;
        let (s, stop) = run_stopping(tr.0, at, &mut out, &mut e);
        t.expect(
            format!("`mab_trainer_run` cancelled {what}"),
            CANCELLED,
            s,
            &e,
        );
        assert_eq!(out, sentinel, "{what}: `out` untouched");
        assert_eq!(stop.seen.len(), calls, "{what}: {:?}", stop.seen);
        assert_eq!(*stop.seen.last().unwrap(), at);
        assert!(
            saved_bytes(source.0, "source-after.safetensors") == before,
            "{what}: the source model changed"
        );
        assert_eq!(
            network_fill(source.0),
            fill_before,
            "{what}: the source model fills differently"
        );
    }
    // After every cancel, the same trainer runs to the end and gives the first run's model.
    let mut out: H = null_mut();
    let (s, stop) = run_stopping(tr.0, (9, 9), &mut out, &mut e);
    t.expect(
        "`mab_trainer_run` after the five cancelled runs, not cancelled",
        OK,
        s,
        &e,
    );
    let again = Owned(out, model_free());
    assert_eq!(stop.seen.len(), 6);
    assert_eq!(
        network_fill(again.0),
        fill_first,
        "a cancelled run leaves nothing behind"
    );
    t.note(
        "after each cancel: the source model, saved, is byte-identical to before; it fills \
         bit-identically; the caller's `out` is untouched; the next full run's model fills \
         bit-identically to one made before any cancel",
        "asserted",
        "",
    );
    t.finish();
}

// ---------------------------------------------------------------------------------------------
// A million frames: each case runs in a child process that reports the growth of its peak
// resident memory over the call.

const MILLION: usize = 1_000_000;
/// `mab_repair`'s case runs at the full million frames too: it reads the caller's arrays frame
/// by frame and solves only the frames with something hidden, so what it holds beyond the
/// filler's arrays is per-frame masks and the result.
const REPAIR_FRAMES: usize = MILLION;

/// (case, documented status, bound on the growth of the process's peak memory over the call,
/// MiB). The bounds are about 1.3× what was measured (see docs/promises.md), so a change that
/// keeps one more copy of the clip fails.
const MILLION_CASES: &[(&str, Status, u64)] = &[
    ("fill_spline", OK, 2000),
    ("fill_linear", OK, 2000),
    ("detect", OK, 2700),
    // Measured 1,590 MiB at 1M frames (1.63 KB a frame: the filler's input and its working
    // copy at the peak; 11.1 KB a frame before the repair stopped copying the clip).
    ("repair_spline", OK, 2100),
];

fn vm_kib(field: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{field} in /proc/self/status"))
}

/// Runs one million-frame case here (in the child) and prints its result line.
fn million_child(case: &str) {
    let mut e = Err::new();
    let fo = fill_defaults();
    // Inputs first, touched, so that the baseline holds them.
    let caller: usize;
    let (status, seconds, before, peak) = match case {
        "fill_spline" | "fill_linear" => {
            let p = positions(MILLION);
            let m = gap_mask_every(MILLION, 31);
            // Written now, so that their pages count in the baseline and not in the call.
            let mut op = vec![1f32; p.len()];
            let mut of = vec![1u8; m.len()];
            let o = FillOptions {
                method: if case == "fill_spline" { 0 } else { 1 },
                ..fo
            };
            caller = 4 * p.len() + m.len() + 4 * op.len() + of.len();
            let call = FillCall::new(null_mut(), &p, &m, MILLION, &o, &mut op, &mut of);
            let measured = measured(call, null_mut(), "", &mut e);
            assert_eq!(
                of.iter().filter(|f| **f == 1).count(),
                1000 * 30 * 3,
                "{}",
                e.text()
            );
            measured
        }
        "detect" => {
            let mut p = positions(MILLION);
            p[3 * (500_000 * 31 + 20)] += 0.06;
            caller = 4 * p.len();
            let mut h: H = null_mut();
            let call = DetectCall {
                options: null(),
                ..DetectCall::new(&p, MILLION, &detect_defaults(), &mut h)
            };
            measured(call, &mut h, "mab_ranges_free", &mut e)
        }
        "repair_spline" => {
            let take = repair_take(300);
            let j = take.info.joints;
            let mut r = Vec::with_capacity(REPAIR_FRAMES * j * 4);
            let mut tr = Vec::with_capacity(REPAIR_FRAMES * 3);
            while r.len() < REPAIR_FRAMES * j * 4 {
                let n = ((REPAIR_FRAMES * j * 4 - r.len()) / (j * 4)).min(take.info.frames);
                r.extend_from_slice(&take.rotations[..n * j * 4]);
                tr.extend_from_slice(&take.translations[..n * 3]);
            }
            let m = gap_mask_every(REPAIR_FRAMES, j);
            caller = 4 * r.len() + 4 * tr.len() + m.len();
            let mut h: H = null_mut();
            let call = RepairCall::new(null_mut(), take.skel.0, &r, &tr, &m, REPAIR_FRAMES, &mut h);
            measured(call, &mut h, "mab_repair_result_free", &mut e)
        }
        other => panic!("unknown case {other}"),
    };
    println!(
        "MILLION_RESULT {case} status={status} before_kib={before} peak_kib={peak} caller_kib={} seconds={seconds:.2} message={}",
        caller / 1024,
        e.text().replace('\n', " ")
    );
}

/// Calls `a` from a reset peak-memory counter: its status, seconds, the resident memory before
/// and the peak (KiB); then frees, with `free` (unless ""), the handle it made in `*out`.
fn measured<A: AbiCall>(a: A, out: *mut H, free: &str, e: &mut Err) -> (Status, f64, u64, u64) {
    let (before, t0) = reset_peak();
    let s = unsafe { a.run(e) };
    let secs = t0.elapsed().as_secs_f64();
    let peak = vm_kib("VmHWM:");
    if s == OK && !free.is_empty() {
        unsafe { sym::<unsafe extern "C" fn(H)>(&format!("{free}\0"))(*out) };
    }
    (s, secs, before, peak)
}

/// All observed but a 30-frame left-arm gap in every 1,000 frames.
fn gap_mask_every(frames: usize, points: usize) -> Vec<u8> {
    let mut m = vec![1u8; frames * points];
    for g in 0..frames / 1000 {
        for f in g * 1000 + 500..g * 1000 + 530 {
            for j in 18..=20 {
                m[f * points + j] = 0;
            }
        }
    }
    m
}

/// Resets the peak-RSS counter to the current RSS (Linux `clear_refs` 5) and returns the RSS
/// in KiB, and the start time.
fn reset_peak() -> (u64, std::time::Instant) {
    // Without the reset, the peak of building the inputs would hide the call's.
    std::fs::write("/proc/self/clear_refs", "5").expect("reset VmHWM (/proc/self/clear_refs)");
    (vm_kib("VmRSS:"), std::time::Instant::now())
}

/// Entry point of the child processes of `large_one_million_frames` (does nothing unless
/// `MAB_MILLION_CASE` names a case).
#[test]
#[ignore]
fn million_frames_child() {
    match std::env::var("MAB_MILLION_CASE") {
        Ok(case) => million_child(&case),
        Result::Err(_) => {
            eprintln!("million_frames_child runs only as large_one_million_frames's child")
        }
    }
}

#[test]
fn large_one_million_frames() {
    let mut t = Table::new("million", "A million frames (peak memory bounded)");
    let exe = std::env::current_exe().unwrap();
    for &(case, want, bound_mib) in MILLION_CASES {
        let out = std::process::Command::new(&exe)
            .args([
                "--exact",
                "million_frames_child",
                "--ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("MAB_MILLION_CASE", case)
            .env("MAB_LIB", library_path())
            .env("MAB_DATA", data())
            .output()
            .expect("run the child");
        let text = String::from_utf8_lossy(&out.stdout);
        let prefix = format!("MILLION_RESULT {case} ");
        let line = text
            .lines()
            .find_map(|l| l.find(&prefix).map(|i| &l[i..]))
            .unwrap_or_else(|| {
                panic!(
                    "{case}: no result\n{text}\n{}",
                    String::from_utf8_lossy(&out.stderr)
                )
            });
        let field = |k: &str| -> String {
            line.split(' ')
                .find_map(|w| w.strip_prefix(&format!("{k}=")))
                .unwrap_or_else(|| panic!("{k} in {line}"))
                .to_string()
        };
        let status: Status = field("status").parse().unwrap();
        let growth_mib = (field("peak_kib").parse::<u64>().unwrap())
            .saturating_sub(field("before_kib").parse::<u64>().unwrap())
            / 1024;
        let input_mib = field("caller_kib").parse::<u64>().unwrap() / 1024;
        let message = line.split_once("message=").map_or("", |(_, m)| m);
        eprintln!(
            "{case}: {} in {} s, peak memory growth {growth_mib} MiB (bound {bound_mib} MiB; \
             caller's arrays {input_mib} MiB)",
            status_name(status),
            field("seconds")
        );
        assert_eq!(status, want, "{case}: {message}");
        assert!(
            growth_mib <= bound_mib,
            "{case}: the call's peak memory grew by {growth_mib} MiB, over its bound of {bound_mib} MiB"
        );
        let what = match case {
            "fill_spline" => "`mab_fill` spline, 1,000,000 frames × 31 points, a 30-frame arm gap per 1,000 frames",
            "fill_linear" => "`mab_fill` linear, the same clip",
            "detect" => "`mab_detect`, 1,000,000 frames × 31 points, one spike",
            "repair_spline" => "`mab_repair` spline, 1,000,000 frames of a 31-joint CMU rig, 1,000 arm gaps",
            other => other,
        };
        t.note(
            what,
            format!(
                "`{}`, peak memory growth ≤ {bound_mib} MiB (caller's arrays: {input_mib} MiB)",
                status_name(want)
            ),
            "",
        );
    }
    t.finish();
}

// ---------------------------------------------------------------------------------------------
// Fuzz regressions: every input a fuzz target crashed on (fuzz/regressions/TARGET/) and every
// seed (fuzz/seeds/TARGET/), through the reader the target calls and through libmab.

#[test]
fn small_fuzz_regressions() {
    use std::panic::{catch_unwind, AssertUnwindSafe};
    let fuzz = repo().join("fuzz");
    let skeleton_text = std::fs::read_to_string(fuzz.join("seeds/asf/tiny.asf")).unwrap();
    let skeleton =
        mab_motion::asf::parse_asf(&skeleton_text, Path::new("fuzz-skeleton.asf")).unwrap();
    let mut replayed = 0;
    let mut seeds = 0;
    for (kind, is_seed) in [("regressions", false), ("seeds", true)] {
        for target in ["asf", "amc", "bvh", "c3d", "modelfile"] {
            let dir = fuzz.join(kind).join(target);
            let Ok(entries) = std::fs::read_dir(&dir) else {
                continue;
            };
            let mut files: Vec<PathBuf> = entries.map(|e| e.unwrap().path()).collect();
            files.sort();
            for path in files {
                let bytes = std::fs::read(&path).unwrap();
                let name = path.display().to_string();
                let text = std::str::from_utf8(&bytes).ok();
                let ok = catch_unwind(AssertUnwindSafe(|| match (target, text) {
                    ("asf", Some(t)) => mab_motion::asf::parse_asf(t, &path).is_ok(),
                    ("amc", Some(t)) => mab_motion::amc::parse_amc(t, &path, &skeleton).is_ok(),
                    ("bvh", Some(t)) => mab_motion::bvh::parse_bvh(t, &path).is_ok(),
                    ("c3d", _) => mab_motion::c3d::parse_c3d(&bytes, &path).is_ok(),
                    ("modelfile", _) => mab_model::modelfile::load_bytes(&bytes).is_ok(),
                    _ => false,
                }))
                .unwrap_or_else(|_| panic!("{name}: the {target} reader panicked"));
                // The same bytes through the C ABI, where it reads the format.
                let mut e = Err::new();
                let abi = match target {
                    "modelfile" => Some(load_status(&bytes, &mut e)),
                    "bvh" | "asf" | "amc" => {
                        let ext = if target == "amc" { "amc" } else { target };
                        let p = scratch().join(format!("replay.{ext}"));
                        std::fs::write(&p, &bytes).unwrap();
                        let asf = scratch().join("replay-skeleton.asf");
                        std::fs::write(&asf, &skeleton_text).unwrap();
                        (target != "asf")
                            .then(|| read_status(&p, (target == "amc").then_some(&*asf), &mut e))
                    }
                    _ => None,
                };
                if let Some(s) = abi {
                    assert_ne!(s, INTERNAL_PANIC, "{name}: {}", e.text());
                    // The ABI reads more (units, kinematics), so it may refuse what the
                    // reader takes, never the other way round.
                    assert!(
                        s != OK || ok,
                        "{name}: the ABI took what the reader refused"
                    );
                }
                if is_seed {
                    assert!(ok, "{name}: a seed must be a valid file");
                    seeds += 1;
                } else {
                    replayed += 1;
                }
            }
        }
    }
    assert!(seeds >= 3, "the committed seeds are replayed");
    eprintln!("fuzz regressions replayed: {replayed}; seeds: {seeds}");
}

/// Writes the tiny model to `$MAB_WRITE_TINY_MODEL` (for scripts/sanitize.sh, which runs the C
/// example's network path on it); does nothing without the variable.
#[test]
#[ignore]
fn write_tiny_model() {
    if let Some(p) = std::env::var_os("MAB_WRITE_TINY_MODEL") {
        std::fs::write(&p, tiny_model_bytes()).unwrap();
    }
}
