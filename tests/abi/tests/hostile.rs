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

fn read_motion(path: &Path) -> Owned {
    let read =
        f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status);
    let p = cpath(path);
    let mut h: H = null_mut();
    let mut e = Err::new();
    let s = unsafe { read(p.as_ptr(), null(), &mut h, e.p(), e.len()) };
    assert_eq!(s, OK, "{}", e.text());
    Owned(h, f!(mab_motion_free: fn(H)))
}

fn motion_info(m: H) -> MotionInfo {
    let get = f!(mab_motion_get_info: fn(H, *mut MotionInfo, *mut c_char, usize) -> Status);
    let mut i = MotionInfo::default();
    assert_eq!(unsafe { get(m, &mut i, null_mut(), 0) }, OK);
    i
}

fn motion_skeleton(m: H) -> Owned {
    let sk = f!(mab_motion_skeleton: fn(H, *mut H, *mut c_char, usize) -> Status);
    let mut h: H = null_mut();
    assert_eq!(unsafe { sk(m, &mut h, null_mut(), 0) }, OK);
    Owned(h, f!(mab_skeleton_free: fn(H)))
}

/// The first `frames` frames of CMU 02_01 in `mab_repair`'s form, with its skeleton.
struct Take {
    _motion: Owned,
    skel: Owned,
    frames: usize,
    joints: usize,
    rotations: Vec<f32>,
    translations: Vec<f32>,
}

fn repair_take(frames: usize) -> Take {
    let m = read_motion(&amc_path());
    let info = motion_info(m.0);
    assert!(info.frames >= frames);
    let arrays = f!(mab_motion_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status);
    let mut r = vec![0f32; info.frames * info.joints * 4];
    let mut t = vec![0f32; info.frames * 3];
    let s = unsafe {
        arrays(
            m.0,
            r.as_mut_ptr(),
            r.len(),
            t.as_mut_ptr(),
            t.len(),
            null_mut(),
            0,
        )
    };
    assert_eq!(s, OK);
    r.truncate(frames * info.joints * 4);
    t.truncate(frames * 3);
    let skel = motion_skeleton(m.0);
    Take {
        _motion: m,
        skel,
        frames,
        joints: info.joints,
        rotations: r,
        translations: t,
    }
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
    let d = f!(mab_fill_options_default: fn(*mut FillOptions) -> Status);
    let mut o = FillOptions::default();
    assert_eq!(unsafe { d(&mut o) }, OK);
    o
}

fn repair_defaults() -> RepairOptions {
    let d = f!(mab_repair_options_default: fn(*mut RepairOptions) -> Status);
    let mut o = RepairOptions::default();
    assert_eq!(unsafe { d(&mut o) }, OK);
    o
}

type SkeletonPositionsFn = unsafe extern "C" fn(
    H,
    *const f32,
    usize,
    *const f32,
    usize,
    usize,
    *mut f32,
    usize,
    *mut c_char,
    usize,
) -> Status;

fn skeleton_positions_fn() -> SkeletonPositionsFn {
    f!(mab_skeleton_positions: fn(H, *const f32, usize, *const f32, usize, usize, *mut f32, usize, *mut c_char, usize) -> Status)
}

type DetectPosesFn = unsafe extern "C" fn(
    H,
    *const f32,
    usize,
    *const f32,
    usize,
    *const u8,
    usize,
    usize,
    f64,
    *const DetectOptions,
    *mut H,
    *mut c_char,
    usize,
) -> Status;

fn detect_poses_fn() -> DetectPosesFn {
    f!(mab_detect_poses: fn(H, *const f32, usize, *const f32, usize, *const u8, usize, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status)
}

fn detect_defaults() -> DetectOptions {
    let d = f!(mab_detect_options_default: fn(*mut DetectOptions) -> Status);
    let mut o = DetectOptions::default();
    assert_eq!(unsafe { d(&mut o) }, OK);
    o
}

fn train_defaults() -> TrainOptions {
    let d = f!(mab_train_options_default: fn(*mut TrainOptions) -> Status);
    let mut o = TrainOptions::default();
    assert_eq!(unsafe { d(&mut o) }, OK);
    o
}

/// A mask over a take: the left arm (rig joints 18..=20) occluded over the middle third.
fn repair_mask(t: &Take) -> Vec<u8> {
    let mut m = vec![1u8; t.frames * t.joints];
    for f in t.frames / 3..2 * t.frames / 3 {
        for j in 18..=20 {
            m[f * t.joints + j] = 0;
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
        ..train_defaults()
    }
}

/// A trainer on the tiny model with one 900-frame clip.
fn trainer(model: H, o: &TrainOptions) -> Owned {
    let mut e = Err::new();
    let mut t: H = null_mut();
    let s = unsafe {
        trainer_new_fn()(
            model,
            null(),
            0,
            null(),
            0,
            null(),
            o,
            &mut t,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    let t = Owned(t, f!(mab_trainer_free: fn(H)));
    let p = positions(900);
    let v = vec![1u8; 900 * 31];
    let s = unsafe {
        add_clip_fn()(
            t.0,
            p.as_ptr(),
            p.len(),
            v.as_ptr(),
            v.len(),
            900,
            120.0,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    t
}

// ---------------------------------------------------------------------------------------------
// NULL for every pointer argument of every export

/// Which parameter a call should pass as NULL ("" = none).
struct Nul<'a>(&'a str);

impl Nul<'_> {
    fn c<T>(&self, name: &str, p: *const T) -> *const T {
        if self.0 == name {
            null()
        } else {
            p
        }
    }
    fn m<T>(&self, name: &str, p: *mut T) -> *mut T {
        if self.0 == name {
            null_mut()
        } else {
            p
        }
    }
}

type Call<'a> = Box<dyn Fn(&Nul, *mut c_char, usize) -> Status + 'a>;

/// One export: the status of its valid call, the pointers it documents as optional (NULL =
/// "not wanted" or "the default": `MAB_STATUS_OK`), and the call.
struct Export<'a> {
    name: &'static str,
    base: Status,
    optional: &'static [&'static str],
    call: Call<'a>,
}

/// Frees `h` when a call made one.
fn made(s: Status, h: H, free: unsafe extern "C" fn(H)) -> Status {
    if s == OK {
        unsafe { free(h) };
    }
    s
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
    let skel = motion_skeleton(motion.0);
    let minfo = motion_info(motion.0);
    let take = repair_take(90);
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
        let s = unsafe {
            f!(mab_detect: fn(*const f32, usize, *const u8, usize, usize, usize, *const i32, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status)(
                spiked.as_ptr(),
                spiked.len(),
                null(),
                0,
                200,
                31,
                null(),
                0,
                120.0,
                null(),
                &mut h,
                null_mut(),
                0,
            )
        };
        assert_eq!(s, OK);
        let r = Owned(h, f!(mab_ranges_free: fn(H)));
        let mut k = 0usize;
        let count = f!(mab_ranges_count: fn(H, *mut usize, *mut c_char, usize) -> Status);
        assert_eq!(unsafe { count(r.0, &mut k, null_mut(), 0) }, OK);
        assert!(k > 0, "the spike is found");
        r
    };
    let result = {
        let mut h: H = null_mut();
        let s = unsafe {
            repair_fn()(
                null_mut(),
                take.skel.0,
                take.rotations.as_ptr(),
                take.rotations.len(),
                take.translations.as_ptr(),
                take.translations.len(),
                rmask.as_ptr(),
                rmask.len(),
                take.frames,
                null(),
                0,
                null(),
                &mut h,
                null_mut(),
                0,
            )
        };
        assert_eq!(s, OK);
        Owned(h, f!(mab_repair_result_free: fn(H)))
    };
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
        let mut m = vec![1u8; take.frames * take.joints];
        for f in 30..60 {
            for j in 18..take.joints {
                m[f * take.joints + j] = 0;
            }
        }
        let mut h: H = null_mut();
        let mut e = Err::new();
        let s = unsafe {
            repair_fn()(
                model.0,
                take.skel.0,
                take.rotations.as_ptr(),
                take.rotations.len(),
                take.translations.as_ptr(),
                take.translations.len(),
                m.as_ptr(),
                m.len(),
                take.frames,
                map.as_ptr(),
                map.len(),
                &o,
                &mut h,
                e.p(),
                e.len(),
            )
        };
        assert_eq!(s, OK, "{}", e.text());
        let r = Owned(h, f!(mab_repair_result_free: fn(H)));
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
    let layout_names = [
        c("root"),
        c("lclavicle"),
        c("rclavicle"),
        c("head"),
        c("lfoot"),
        c("rfoot"),
    ];
    let layout = LayoutNames {
        root: layout_names[0].as_ptr(),
        left_shoulder: layout_names[1].as_ptr(),
        right_shoulder: layout_names[2].as_ptr(),
        head: layout_names[3].as_ptr(),
        left_foot: layout_names[4].as_ptr(),
        right_foot: layout_names[5].as_ptr(),
    };
    let sk_names = [c("hips"), c("thigh"), c("shin")];
    let sk_ptrs: Vec<*const c_char> = sk_names.iter().map(|n| n.as_ptr()).collect();
    let sk_parents = [-1i32, 0, 1];
    let sk_offsets = [0.0f32, 1.0, 0.0, 0.1, 0.0, 0.0, 0.0, -0.4, 0.0];
    let sk_rots = [
        1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
    ];
    let sk_ends = [0.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.4, 0.0];

    let model_h = model.0;
    let mut list: Vec<Export> = Vec::new();
    macro_rules! export {
        ($name:literal, $base:expr, [$($opt:literal),*], $call:expr) => {
            list.push(Export { name: $name, base: $base, optional: &[$($opt),*], call: Box::new($call) })
        };
    }
    export!(
        "mab_set_threads",
        crate::INVALID_VALUE,
        [],
        |_n, e, el| unsafe {
            // 0 threads is always refused, whether or not the pools have started.
            f!(mab_set_threads: fn(usize, *mut c_char, usize) -> Status)(0, e, el)
        }
    );
    export!("mab_detect_options_default", OK, [], |n, _e, _el| unsafe {
        let mut o = DetectOptions::default();
        f!(mab_detect_options_default: fn(*mut DetectOptions) -> Status)(n.m("out", &mut o))
    });
    export!(
        "mab_detect",
        OK,
        ["mask", "parents", "options"],
        |n, e, el| unsafe {
            let mut h: H = null_mut();
            let s = f!(mab_detect: fn(*const f32, usize, *const u8, usize, usize, usize, *const i32, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status)(
                n.c("positions", p50.as_ptr()),
                p50.len(),
                n.c("mask", m50.as_ptr()),
                m50.len(),
                50,
                31,
                n.c("parents", cmu_parents.as_ptr()),
                31,
                120.0,
                n.c("options", &dopt),
                n.m("out", &mut h),
                e,
                el,
            );
            made(s, h, f!(mab_ranges_free: fn(H)))
        }
    );
    export!(
        "mab_detect_poses",
        OK,
        ["keyed", "options"],
        |n, e, el| unsafe {
            let mut h: H = null_mut();
            let keyed = vec![1u8; take.frames * take.joints];
            let s = detect_poses_fn()(
                n.m("skeleton", take.skel.0),
                n.c("rotations", take.rotations.as_ptr()),
                take.rotations.len(),
                n.c("translations", take.translations.as_ptr()),
                take.translations.len(),
                n.c("keyed", keyed.as_ptr()),
                keyed.len(),
                take.frames,
                120.0,
                n.c("options", &dopt),
                n.m("out", &mut h),
                e,
                el,
            );
            made(s, h, f!(mab_ranges_free: fn(H)))
        }
    );
    export!("mab_ranges_count", OK, [], |n, e, el| unsafe {
        let mut k = 0usize;
        f!(mab_ranges_count: fn(H, *mut usize, *mut c_char, usize) -> Status)(
            n.m("ranges", ranges.0),
            n.m("out", &mut k),
            e,
            el,
        )
    });
    export!("mab_ranges_get", OK, [], |n, e, el| unsafe {
        let mut r = Range::default();
        f!(mab_ranges_get: fn(H, usize, *mut Range, *mut c_char, usize) -> Status)(
            n.m("ranges", ranges.0),
            0,
            n.m("out", &mut r),
            e,
            el,
        )
    });
    export!("mab_method_at", OK, [], |n, e, el| unsafe {
        let mut info = MethodInfo::default();
        f!(mab_method_at: fn(usize, *mut MethodInfo, *mut c_char, usize) -> Status)(
            0,
            n.m("out", &mut info),
            e,
            el,
        )
    });
    export!("mab_fill_options_default", OK, [], |n, _e, _el| unsafe {
        let mut o = FillOptions::default();
        f!(mab_fill_options_default: fn(*mut FillOptions) -> Status)(n.m("out", &mut o))
    });
    export!(
        "mab_fill",
        OK,
        ["model", "parents", "options", "out_confidence"],
        |n, e, el| unsafe {
            let mut op = vec![0f32; p50.len()];
            let mut of = vec![0u8; m50.len()];
            let mut oc = vec![0f32; m50.len()];
            fill_fn()(
                n.m("model", model_h),
                n.c("positions", p50.as_ptr()),
                p50.len(),
                n.c("mask", m50.as_ptr()),
                m50.len(),
                50,
                31,
                n.c("parents", cmu_parents.as_ptr()),
                31,
                n.c("options", &fo),
                n.m("out_positions", op.as_mut_ptr()),
                op.len(),
                n.m("out_filled", of.as_mut_ptr()),
                of.len(),
                n.m("out_confidence", oc.as_mut_ptr()),
                oc.len(),
                e,
                el,
            )
        }
    );
    export!("mab_model_load_default", OK, [], |n, e, el| unsafe {
        let mut h: H = null_mut();
        let s = f!(mab_model_load_default: fn(*mut H, *mut c_char, usize) -> Status)(
            n.m("out", &mut h),
            e,
            el,
        );
        // Until a default model is embedded its valid call is NO_DEFAULT_MODEL.
        if s == NO_DEFAULT_MODEL {
            OK
        } else {
            made(s, h, model_free())
        }
    });
    export!("mab_model_load_file", OK, [], |n, e, el| unsafe {
        let mut h: H = null_mut();
        let p = cpath(tiny_model_file());
        let s = f!(mab_model_load_file: fn(*const c_char, *mut H, *mut c_char, usize) -> Status)(
            n.c("path", p.as_ptr()),
            n.m("out", &mut h),
            e,
            el,
        );
        made(s, h, model_free())
    });
    export!("mab_model_load_bytes", OK, [], |n, e, el| unsafe {
        let mut h: H = null_mut();
        let s = f!(mab_model_load_bytes: fn(*const u8, usize, *mut H, *mut c_char, usize) -> Status)(
            n.c("bytes", model_bytes.as_ptr()),
            model_bytes.len(),
            n.m("out", &mut h),
            e,
            el,
        );
        made(s, h, model_free())
    });
    export!("mab_model_get_info", OK, [], |n, e, el| unsafe {
        let mut i = ModelInfo::default();
        f!(mab_model_get_info: fn(H, *mut ModelInfo, *mut c_char, usize) -> Status)(
            n.m("model", model_h),
            n.m("out", &mut i),
            e,
            el,
        )
    });
    export!(
        "mab_model_joint_name",
        OK,
        ["model", "out_len"],
        |n, e, el| unsafe {
            let mut buf = [0 as c_char; 64];
            let mut len = 0usize;
            f!(mab_model_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("model", model_h),
                3,
                n.m("buf", buf.as_mut_ptr()),
                64,
                n.m("out_len", &mut len),
                e,
                el,
            )
        }
    );
    export!("mab_model_parents", OK, [], |n, e, el| unsafe {
        let mut p = [0i32; 31];
        f!(mab_model_parents: fn(H, *mut i32, usize, *mut c_char, usize) -> Status)(
            n.m("model", model_h),
            n.m("parents", p.as_mut_ptr()),
            31,
            e,
            el,
        )
    });
    export!(
        "mab_model_training_json",
        OK,
        ["out_len"],
        |n, e, el| unsafe {
            let mut buf = vec![0 as c_char; 1 << 16];
            let mut len = 0usize;
            f!(mab_model_training_json: fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("model", model_h),
                n.m("buf", buf.as_mut_ptr()),
                buf.len(),
                n.m("out_len", &mut len),
                e,
                el,
            )
        }
    );
    export!("mab_model_save", OK, [], |n, e, el| unsafe {
        f!(mab_model_save: fn(H, *const c_char, *mut c_char, usize) -> Status)(
            n.m("model", model_h),
            n.c("path", saved.as_ptr()),
            e,
            el,
        )
    });
    export!(
        "mab_skeleton_new",
        OK,
        ["rest_orientations", "ends"],
        |n, e, el| unsafe {
            let mut h: H = null_mut();
            let s = f!(mab_skeleton_new: fn(*const *const c_char, usize, *const i32, usize, *const f32, usize, *const f32, usize, *const f32, usize, *mut H, *mut c_char, usize) -> Status)(
                n.c("names", sk_ptrs.as_ptr()),
                3,
                n.c("parents", sk_parents.as_ptr()),
                3,
                n.c("offsets", sk_offsets.as_ptr()),
                9,
                n.c("rest_orientations", sk_rots.as_ptr()),
                12,
                n.c("ends", sk_ends.as_ptr()),
                9,
                n.m("out", &mut h),
                e,
                el,
            );
            made(s, h, f!(mab_skeleton_free: fn(H)))
        }
    );
    export!(
        "mab_skeleton_counts",
        OK,
        ["joints", "points"],
        |n, e, el| unsafe {
            let (mut j, mut p) = (0usize, 0usize);
            f!(mab_skeleton_counts: fn(H, *mut usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("skeleton", skel.0),
                n.m("joints", &mut j),
                n.m("points", &mut p),
                e,
                el,
            )
        }
    );
    export!(
        "mab_skeleton_joint_name",
        OK,
        ["out_len"],
        |n, e, el| unsafe {
            let mut buf = [0 as c_char; 64];
            let mut len = 0usize;
            f!(mab_skeleton_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("skeleton", skel.0),
                1,
                n.m("buf", buf.as_mut_ptr()),
                64,
                n.m("out_len", &mut len),
                e,
                el,
            )
        }
    );
    export!(
        "mab_skeleton_point_name",
        OK,
        ["out_len"],
        |n, e, el| unsafe {
            let mut buf = [0 as c_char; 64];
            let mut len = 0usize;
            f!(mab_skeleton_point_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("skeleton", skel.0),
                1,
                n.m("buf", buf.as_mut_ptr()),
                64,
                n.m("out_len", &mut len),
                e,
                el,
            )
        }
    );
    export!(
        "mab_skeleton_parents",
        OK,
        ["parents", "point_parents"],
        |n, e, el| unsafe {
            let mut jp = vec![0i32; minfo.joints];
            let mut pp = vec![0i32; minfo.points];
            f!(mab_skeleton_parents: fn(H, *mut i32, usize, *mut i32, usize, *mut c_char, usize) -> Status)(
                n.m("skeleton", skel.0),
                n.m("parents", jp.as_mut_ptr()),
                jp.len(),
                n.m("point_parents", pp.as_mut_ptr()),
                pp.len(),
                e,
                el,
            )
        }
    );
    export!(
        "mab_skeleton_rest",
        OK,
        ["offsets", "rest_orientations", "ends"],
        |n, e, el| unsafe {
            let j = minfo.joints;
            let (mut o, mut r, mut en) = (vec![0f32; j * 3], vec![0f32; j * 4], vec![0f32; j * 3]);
            f!(mab_skeleton_rest: fn(H, *mut f32, usize, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status)(
                n.m("skeleton", skel.0),
                n.m("offsets", o.as_mut_ptr()),
                o.len(),
                n.m("rest_orientations", r.as_mut_ptr()),
                r.len(),
                n.m("ends", en.as_mut_ptr()),
                en.len(),
                e,
                el,
            )
        }
    );
    export!("mab_motion_read", OK, ["asf_path"], |n, e, el| unsafe {
        let mut h: H = null_mut();
        let s = f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status)(
            n.c("path", amc.as_ptr()),
            n.c("asf_path", asf.as_ptr()),
            n.m("out", &mut h),
            e,
            el,
        );
        made(s, h, f!(mab_motion_free: fn(H)))
    });
    export!("mab_motion_get_info", OK, [], |n, e, el| unsafe {
        let mut i = MotionInfo::default();
        f!(mab_motion_get_info: fn(H, *mut MotionInfo, *mut c_char, usize) -> Status)(
            n.m("motion", motion.0),
            n.m("out", &mut i),
            e,
            el,
        )
    });
    export!("mab_motion_skeleton", OK, [], |n, e, el| unsafe {
        let mut h: H = null_mut();
        let s = f!(mab_motion_skeleton: fn(H, *mut H, *mut c_char, usize) -> Status)(
            n.m("motion", motion.0),
            n.m("out", &mut h),
            e,
            el,
        );
        made(s, h, f!(mab_skeleton_free: fn(H)))
    });
    export!(
        "mab_motion_pose_arrays",
        OK,
        ["rotations", "translations"],
        |n, e, el| unsafe {
            let mut r = vec![0f32; minfo.frames * minfo.joints * 4];
            let mut t = vec![0f32; minfo.frames * 3];
            f!(mab_motion_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status)(
                n.m("motion", motion.0),
                n.m("rotations", r.as_mut_ptr()),
                r.len(),
                n.m("translations", t.as_mut_ptr()),
                t.len(),
                e,
                el,
            )
        }
    );
    export!("mab_motion_positions", OK, [], |n, e, el| unsafe {
        let mut p = vec![0f32; minfo.frames * minfo.points * 3];
        f!(mab_motion_positions: fn(H, *mut f32, usize, *mut c_char, usize) -> Status)(
            n.m("motion", motion.0),
            n.m("positions", p.as_mut_ptr()),
            p.len(),
            e,
            el,
        )
    });
    export!("mab_skeleton_positions", OK, [], |n, e, el| unsafe {
        let mut p = vec![0f32; take.frames * minfo.points * 3];
        skeleton_positions_fn()(
            n.m("skeleton", take.skel.0),
            n.c("rotations", take.rotations.as_ptr()),
            take.rotations.len(),
            n.c("translations", take.translations.as_ptr()),
            take.translations.len(),
            take.frames,
            n.m("out_positions", p.as_mut_ptr()),
            p.len(),
            e,
            el,
        )
    });
    export!("mab_repair_options_default", OK, [], |n, _e, _el| unsafe {
        let mut o = RepairOptions::default();
        f!(mab_repair_options_default: fn(*mut RepairOptions) -> Status)(n.m("out", &mut o))
    });
    export!(
        "mab_repair",
        OK,
        ["model", "joint_map", "options"],
        |n, e, el| unsafe {
            let mut h: H = null_mut();
            let map: Vec<i32> = (0..31).collect();
            let s = repair_fn()(
                n.m("model", model_h),
                n.m("skeleton", take.skel.0),
                n.c("rotations", take.rotations.as_ptr()),
                take.rotations.len(),
                n.c("translations", take.translations.as_ptr()),
                take.translations.len(),
                n.c("mask", rmask.as_ptr()),
                rmask.len(),
                take.frames,
                n.c("joint_map", map.as_ptr()),
                31,
                n.c("options", &ro),
                n.m("out", &mut h),
                e,
                el,
            );
            made(s, h, f!(mab_repair_result_free: fn(H)))
        }
    );
    export!("mab_skeleton_map", OK, ["model"], |n, e, el| unsafe {
        let mut map = [0i32; 31];
        f!(mab_skeleton_map: fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status)(
            n.m("model", model_h),
            n.m("skeleton", skel.0),
            n.m("out_map", map.as_mut_ptr()),
            31,
            e,
            el,
        )
    });
    export!("mab_repair_result_counts", OK, [], |n, e, el| unsafe {
        let mut c = RepairCounts::default();
        f!(mab_repair_result_counts: fn(H, *mut RepairCounts, *mut c_char, usize) -> Status)(
            n.m("result", result.0),
            n.m("out", &mut c),
            e,
            el,
        )
    });
    export!(
        "mab_repair_result_pose_arrays",
        OK,
        ["rotations", "translations", "changed"],
        |n, e, el| unsafe {
            let mut r = vec![0f32; take.rotations.len()];
            let mut t = vec![0f32; take.translations.len()];
            let mut ch = vec![0u8; rmask.len()];
            f!(mab_repair_result_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut u8, usize, *mut c_char, usize) -> Status)(
                n.m("result", result.0),
                n.m("rotations", r.as_mut_ptr()),
                r.len(),
                n.m("translations", t.as_mut_ptr()),
                t.len(),
                n.m("changed", ch.as_mut_ptr()),
                ch.len(),
                e,
                el,
            )
        }
    );
    export!("mab_repair_result_bone", OK, [], |n, e, el| unsafe {
        let mut b = BoneReport::default();
        f!(mab_repair_result_bone: fn(H, usize, *mut BoneReport, *mut c_char, usize) -> Status)(
            n.m("result", result.0),
            0,
            n.m("out", &mut b),
            e,
            el,
        )
    });
    export!(
        "mab_repair_result_bone_name",
        OK,
        ["out_len"],
        |n, e, el| unsafe {
            let mut buf = [0 as c_char; 64];
            let mut len = 0usize;
            f!(mab_repair_result_bone_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("result", result.0),
                0,
                n.m("buf", buf.as_mut_ptr()),
                64,
                n.m("out_len", &mut len),
                e,
                el,
            )
        }
    );
    export!(
        "mab_repair_result_unmapped_name",
        OK,
        ["out_len"],
        |n, e, el| unsafe {
            let mut buf = [0 as c_char; 64];
            let mut len = 0usize;
            f!(mab_repair_result_unmapped_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("result", unmapped.0),
                0,
                n.m("buf", buf.as_mut_ptr()),
                64,
                n.m("out_len", &mut len),
                e,
                el,
            )
        }
    );
    export!(
        "mab_repair_result_report_json",
        OK,
        ["out_len"],
        |n, e, el| unsafe {
            let mut buf = vec![0 as c_char; 1 << 16];
            let mut len = 0usize;
            f!(mab_repair_result_report_json: fn(H, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status)(
                n.m("result", result.0),
                n.m("buf", buf.as_mut_ptr()),
                buf.len(),
                n.m("out_len", &mut len),
                e,
                el,
            )
        }
    );
    export!("mab_train_options_default", OK, [], |n, _e, _el| unsafe {
        let mut o = TrainOptions::default();
        f!(mab_train_options_default: fn(*mut TrainOptions) -> Status)(n.m("out", &mut o))
    });
    export!(
        "mab_trainer_new",
        OK,
        ["layout", "options"],
        |n, e, el| unsafe {
            // The model's own joint set, given explicitly, so that names and parents are read.
            let mut h: H = null_mut();
            let s = trainer_new_fn()(
                n.m("model", model_h),
                n.c("joint_names", name_ptrs.as_ptr()),
                31,
                n.c("parents", cmu_parents.as_ptr()),
                31,
                n.c("layout", &layout),
                n.c("options", &to),
                n.m("out", &mut h),
                e,
                el,
            );
            made(s, h, f!(mab_trainer_free: fn(H)))
        }
    );
    export!("mab_trainer_add_clip", OK, [], |n, e, el| unsafe {
        let v = vec![1u8; 50 * 31];
        add_clip_fn()(
            n.m("trainer", tr.0),
            n.c("positions", p50.as_ptr()),
            p50.len(),
            n.c("mask", v.as_ptr()),
            v.len(),
            50,
            120.0,
            e,
            el,
        )
    });
    export!("mab_trainer_get_info", OK, [], |n, e, el| unsafe {
        let mut i = TrainerInfo::default();
        f!(mab_trainer_get_info: fn(H, *mut TrainerInfo, *mut c_char, usize) -> Status)(
            n.m("trainer", tr.0),
            n.m("out", &mut i),
            e,
            el,
        )
    });
    export!(
        "mab_trainer_run",
        OK,
        ["progress", "user"],
        |n, e, el| unsafe {
            let mut steps: Vec<(usize, f64)> = Vec::new();
            let mut h: H = null_mut();
            let progress: Progress = if n.0 == "progress" {
                None
            } else {
                Some(record_steps)
            };
            let s = run_fn()(
                n.m("trainer", tr.0),
                progress,
                n.m("user", &mut steps as *mut _ as *mut c_void),
                n.m("out", &mut h),
                e,
                el,
            );
            made(s, h, model_free())
        }
    );

    let mut table = Table::new("null", "NULL for every pointer argument");
    let mut err_rows = 0;
    for x in &list {
        let proto = in_header[x.name];
        let mut e = Err::new();
        let base = (x.call)(&Nul(""), e.p(), e.len());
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
                let s = (x.call)(&Nul(""), null_mut(), 1024);
                assert_eq!(s, x.base, "{}: err = NULL", x.name);
                err_rows += 1;
                continue;
            }
            let want = if x.optional.contains(&param.as_str()) {
                OK
            } else {
                NULL_ARGUMENT
            };
            let s = (x.call)(&Nul(param), e.p(), e.len());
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

/// `mab_fill` on caller-made arrays, returning the status; outputs sized by `points`.
struct FillCase<'a> {
    model: H,
    p: &'a [f32],
    m: &'a [u8],
    frames: usize,
    points: usize,
    parents: Option<&'a [i32]>,
    o: FillOptions,
    out_len: Option<usize>,
}

impl FillCase<'_> {
    fn run(&self, e: &mut Err) -> (Status, Vec<f32>, Vec<u8>) {
        let n = self.out_len.unwrap_or(self.p.len());
        let mut op = vec![7f32; n];
        let mut of = vec![7u8; n / 3];
        let mut oc = vec![7f32; n / 3];
        let (pp, pl) = self.parents.map_or((null(), 0), |p| (p.as_ptr(), p.len()));
        let s = unsafe {
            fill_fn()(
                self.model,
                self.p.as_ptr(),
                self.p.len(),
                self.m.as_ptr(),
                self.m.len(),
                self.frames,
                self.points,
                pp,
                pl,
                &self.o,
                op.as_mut_ptr(),
                op.len(),
                of.as_mut_ptr(),
                of.len(),
                oc.as_mut_ptr(),
                oc.len(),
                e.p(),
                e.len(),
            )
        };
        if s != OK {
            assert!(
                op.iter().all(|v| *v == 7.0) && of.iter().all(|v| *v == 7),
                "outputs written on failure"
            );
        }
        (s, op, of)
    }
}

#[test]
fn small_shapes_and_values() {
    let mut t = Table::new("shapes", "Shapes and values");
    let mut e = Err::new();
    let model = tiny_model();
    let fo = fill_defaults();
    let p = positions(60);
    let m = gap_mask(60, 31);
    let base = FillCase {
        model: null_mut(),
        p: &p,
        m: &m,
        frames: 60,
        points: 31,
        parents: None,
        o: fo,
        out_len: None,
    };
    let (s, out, filled) = base.run(&mut e);
    assert_eq!(s, OK, "{}", e.text());
    assert!(out.iter().all(|v| v.is_finite()));
    assert_eq!(filled.iter().filter(|f| **f == 1).count(), 20 * 3);

    // Empty and tiny arrays.
    let empty: [f32; 0] = [];
    let none: [u8; 0] = [];
    let s = FillCase {
        p: &empty,
        m: &none,
        frames: 0,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect("`mab_fill`: zero frames (empty arrays)", BAD_SHAPE, s, &e);
    let s = FillCase {
        p: &empty,
        m: &none,
        points: 0,
        frames: 60,
        parents: Some(&[]),
        ..base
    }
    .run(&mut e)
    .0;
    t.expect("`mab_fill`: zero points", BAD_SHAPE, s, &e);
    let one = &p[..93];
    let s = FillCase {
        p: one,
        m: &m[..31],
        frames: 1,
        ..base
    }
    .run(&mut e);
    t.expect("`mab_fill`: one frame, all observed", OK, s.0, &e);
    assert_eq!(&s.1[..], one, "copied as it was");
    let mut one_gap = vec![1u8; 31];
    one_gap[20] = 0;
    let s = FillCase {
        p: one,
        m: &one_gap,
        frames: 1,
        ..base
    }
    .run(&mut e);
    t.expect(
        "`mab_fill`: one frame, one point missing (spline)",
        OK,
        s.0,
        &e,
    );
    assert_eq!(s.2[20], 1);
    assert!(
        s.1[60..63].iter().all(|v| v.is_finite()),
        "filled from its parent"
    );
    for (name, method) in [("linear", 1u32), ("pca", 2)] {
        let o = FillOptions { method, ..fo };
        let s = FillCase {
            p: one,
            m: &one_gap,
            frames: 1,
            o,
            ..base
        }
        .run(&mut e)
        .0;
        t.expect(
            format!("`mab_fill`: one frame, one point missing ({name})"),
            OK,
            s,
            &e,
        );
    }
    let o = FillOptions { method: 3, ..fo };
    let s = FillCase {
        model: model.0,
        p: one,
        m: &one_gap,
        frames: 1,
        o,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill`: one frame, one point missing (network)",
        OK,
        s,
        &e,
    );

    // Non-finite values.
    for (what, v) in [
        ("NaN", f32::NAN),
        ("+Inf", f32::INFINITY),
        ("-Inf", f32::NEG_INFINITY),
    ] {
        let mut bad = p.clone();
        bad[3 * (5 * 31 + 2) + 1] = v;
        let s = FillCase { p: &bad, ..base }.run(&mut e).0;
        t.expect(
            format!("`mab_fill`: {what} in an observed entry"),
            INVALID_VALUE,
            s,
            &e,
        );
        assert!(e.text().contains("frame 5"), "{}", e.text());
    }
    let mut hidden = p.clone();
    for (k, seen) in m.iter().enumerate() {
        if *seen == 0 {
            hidden[3 * k..3 * k + 3].copy_from_slice(&[f32::NAN, f32::INFINITY, -f32::INFINITY]);
        }
    }
    let s = FillCase { p: &hidden, ..base }.run(&mut e);
    t.expect(
        "`mab_fill`: NaN and Inf under the mask (not read)",
        OK,
        s.0,
        &e,
    );
    assert_eq!(s.1, out, "garbage under the mask does not change the fill");
    let mut bad = p.clone();
    bad[7] = f32::NAN;
    let o = FillOptions { method: 3, ..fo };
    let s = FillCase {
        model: model.0,
        p: &bad,
        o,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill` (network): NaN in an observed entry",
        INVALID_VALUE,
        s,
        &e,
    );

    // Masks.
    let nothing = vec![0u8; m.len()];
    for (name, method) in [("spline", 0u32), ("linear", 1), ("pca", 2)] {
        let o = FillOptions { method, ..fo };
        let s = FillCase {
            m: &nothing,
            o,
            ..base
        }
        .run(&mut e)
        .0;
        t.expect(
            format!("`mab_fill` ({name}): all-missing mask"),
            NOTHING_OBSERVED,
            s,
            &e,
        );
    }
    let o = FillOptions { method: 3, ..fo };
    let s = FillCase {
        model: model.0,
        m: &nothing,
        o,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill` (network): all-missing mask",
        NOTHING_OBSERVED,
        s,
        &e,
    );
    let mut two = m.clone();
    two[40] = 2;
    let s = FillCase { m: &two, ..base }.run(&mut e).0;
    t.expect("`mab_fill`: a mask value of 2", INVALID_VALUE, s, &e);
    let mut ff = m.clone();
    ff[41] = 255;
    let s = FillCase { m: &ff, ..base }.run(&mut e).0;
    t.expect("`mab_fill`: a mask value of 255", INVALID_VALUE, s, &e);
    // A point missing in every frame of a rig without parents: nothing to take it from.
    let p5 = &positions(60)
        .chunks(93)
        .flat_map(|f| f[..15].to_vec())
        .collect::<Vec<f32>>();
    let mut m5 = vec![1u8; 60 * 5];
    for f in 0..60 {
        m5[f * 5 + 4] = 0;
    }
    let s = FillCase {
        p: p5,
        m: &m5,
        points: 5,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill`: a point missing in every frame, 5 points, no parents",
        INVALID_VALUE,
        s,
        &e,
    );

    // Lengths that do not match.
    let s = FillCase {
        p: &p[..p.len() - 1],
        out_len: Some(p.len()),
        ..base
    }
    .run(&mut e)
    .0;
    t.expect("`mab_fill`: positions one element short", BAD_SHAPE, s, &e);
    let s = FillCase {
        m: &m[..m.len() - 1],
        ..base
    }
    .run(&mut e)
    .0;
    t.expect("`mab_fill`: mask one element short", BAD_SHAPE, s, &e);
    let s = FillCase { frames: 61, ..base }.run(&mut e).0;
    t.expect(
        "`mab_fill`: `frames` one more than the arrays hold",
        BAD_SHAPE,
        s,
        &e,
    );
    let s = FillCase {
        out_len: Some(p.len() + 3),
        ..base
    }
    .run(&mut e)
    .0;
    t.expect("`mab_fill`: outputs one point too long", BAD_SHAPE, s, &e);
    let s = FillCase {
        parents: Some(&[-1; 30]),
        ..base
    }
    .run(&mut e)
    .0;
    t.expect("`mab_fill`: 30 parents for 31 points", BAD_SHAPE, s, &e);
    let s = FillCase {
        frames: usize::MAX / 2,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill`: `frames` = SIZE_MAX/2 (the product overflows)",
        BAD_SHAPE,
        s,
        &e,
    );
    let s = FillCase {
        points: usize::MAX / 4,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect("`mab_fill`: `points` = SIZE_MAX/4", BAD_SHAPE, s, &e);
    let mut cyc = vec![0i32; 31];
    cyc[0] = 1;
    cyc[1] = 0;
    let s = FillCase {
        parents: Some(&cyc),
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill`: parents that form a cycle",
        INVALID_VALUE,
        s,
        &e,
    );

    // Joint counts the model does not know.
    let o = FillOptions { method: 3, ..fo };
    let s = FillCase {
        model: model.0,
        p: p5,
        m: &vec![1u8; 300],
        points: 5,
        o,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill` (network, 31-joint model): 5 points",
        BAD_SHAPE,
        s,
        &e,
    );
    let p32: Vec<f32> = p
        .chunks(93)
        .flat_map(|f| {
            let mut v = f.to_vec();
            v.extend_from_slice(&f[..3]);
            v
        })
        .collect();
    let s = FillCase {
        model: model.0,
        p: &p32,
        m: &vec![1u8; 60 * 32],
        points: 32,
        o,
        ..base
    }
    .run(&mut e)
    .0;
    t.expect(
        "`mab_fill` (network, 31-joint model): 32 points",
        BAD_SHAPE,
        s,
        &e,
    );
    let s = FillCase { o, ..base }.run(&mut e).0;
    t.expect(
        "`mab_fill`: `MAB_METHOD_MAB` without a model",
        MODEL_REQUIRED,
        s,
        &e,
    );

    // Options.
    for (what, o) in [
        ("method 9", FillOptions { method: 9, ..fo }),
        ("edge 5", FillOptions { edge: 5, ..fo }),
        ("fps 0", FillOptions { fps: 0.0, ..fo }),
        ("fps -120", FillOptions { fps: -120.0, ..fo }),
        (
            "fps NaN",
            FillOptions {
                fps: f64::NAN,
                ..fo
            },
        ),
        (
            "fps +Inf",
            FillOptions {
                fps: f64::INFINITY,
                ..fo
            },
        ),
    ] {
        let s = FillCase { o, ..base }.run(&mut e).0;
        t.expect(
            format!("`mab_fill`: options with {what}"),
            INVALID_VALUE,
            s,
            &e,
        );
    }
    let o = FillOptions {
        max_gap: usize::MAX,
        ..fo
    };
    let s = FillCase { o, ..base }.run(&mut e).0;
    t.expect("`mab_fill`: `max_gap` = SIZE_MAX", OK, s, &e);
    // Misaligned input.
    let mut raw = vec![0u8; p.len() * 4 + 4];
    let odd = unsafe { raw.as_mut_ptr().add(1) } as *const f32;
    let mut op = vec![0f32; p.len()];
    let mut of = vec![0u8; m.len()];
    let s = unsafe {
        fill_fn()(
            null_mut(),
            odd,
            p.len(),
            m.as_ptr(),
            m.len(),
            60,
            31,
            null(),
            0,
            &fo,
            op.as_mut_ptr(),
            op.len(),
            of.as_mut_ptr(),
            of.len(),
            null_mut(),
            0,
            e.p(),
            e.len(),
        )
    };
    t.expect(
        "`mab_fill`: positions not aligned to 4 bytes",
        INVALID_VALUE,
        s,
        &e,
    );

    // Message buffers.
    let mut tiny = [0x55 as c_char; 1];
    let s = unsafe {
        fill_fn()(
            null_mut(),
            p.as_ptr(),
            p.len() - 1,
            m.as_ptr(),
            m.len(),
            60,
            31,
            null(),
            0,
            &fo,
            op.as_mut_ptr(),
            op.len(),
            of.as_mut_ptr(),
            of.len(),
            null_mut(),
            0,
            tiny.as_mut_ptr(),
            1,
        )
    };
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
    let s = unsafe {
        fill_fn()(
            null_mut(),
            p.as_ptr(),
            p.len() - 1,
            m.as_ptr(),
            m.len(),
            60,
            31,
            null(),
            0,
            &fo,
            op.as_mut_ptr(),
            op.len(),
            of.as_mut_ptr(),
            of.len(),
            null_mut(),
            0,
            untouched.as_mut_ptr(),
            0,
        )
    };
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

type DetectFn = unsafe extern "C" fn(
    *const f32,
    usize,
    *const u8,
    usize,
    usize,
    usize,
    *const i32,
    usize,
    f64,
    *const DetectOptions,
    *mut H,
    *mut c_char,
    usize,
) -> Status;

fn detect_cases(t: &mut Table, e: &mut Err) {
    let detect: DetectFn = f!(mab_detect: fn(*const f32, usize, *const u8, usize, usize, usize, *const i32, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status);
    let free = f!(mab_ranges_free: fn(H));
    let o = detect_defaults();
    let p = positions(120);
    let run = |p: &[f32],
               m: Option<&[u8]>,
               frames: usize,
               points: usize,
               parents: Option<&[i32]>,
               fps: f64,
               o: &DetectOptions,
               e: &mut Err| {
        let mut h: H = null_mut();
        let (mp, ml) = m.map_or((null(), 0), |m| (m.as_ptr(), m.len()));
        let (pp, pl) = parents.map_or((null(), 0), |p| (p.as_ptr(), p.len()));
        let s = unsafe {
            detect(
                p.as_ptr(),
                p.len(),
                mp,
                ml,
                frames,
                points,
                pp,
                pl,
                fps,
                o,
                &mut h,
                e.p(),
                e.len(),
            )
        };
        if s == OK {
            unsafe { free(h) };
        } else {
            assert!(h.is_null());
        }
        s
    };
    let s = run(&[], None, 0, 31, None, 120.0, &o, e);
    t.expect("`mab_detect`: zero frames", BAD_SHAPE, s, e);
    let s = run(&p[..93], None, 1, 31, None, 120.0, &o, e);
    t.expect("`mab_detect`: one frame", OK, s, e);
    let s = run(&p[..93 * 4], None, 4, 31, None, 120.0, &o, e);
    t.expect(
        "`mab_detect`: four frames (shorter than the spike stencil)",
        OK,
        s,
        e,
    );
    let mut nan = p.clone();
    nan[100] = f32::NAN;
    let s = run(&nan, None, 120, 31, None, 120.0, &o, e);
    t.expect(
        "`mab_detect`: NaN in an observed entry",
        INVALID_VALUE,
        s,
        e,
    );
    let mut inf = p.clone();
    inf[200] = f32::INFINITY;
    let s = run(&inf, None, 120, 31, None, 120.0, &o, e);
    t.expect(
        "`mab_detect`: Inf in an observed entry",
        INVALID_VALUE,
        s,
        e,
    );
    let nothing = vec![0u8; 120 * 31];
    let s = run(&p, Some(&nothing), 120, 31, None, 120.0, &o, e);
    t.expect("`mab_detect`: all-missing mask", OK, s, e);
    let s = run(&p, Some(&nothing[..100]), 120, 31, None, 120.0, &o, e);
    t.expect(
        "`mab_detect`: mask length 100 for 120 × 31",
        BAD_SHAPE,
        s,
        e,
    );
    let s = run(&p[..p.len() - 3], None, 120, 31, None, 120.0, &o, e);
    t.expect("`mab_detect`: positions one point short", BAD_SHAPE, s, e);
    let s = run(&p, None, 120, 31, None, 0.0, &o, e);
    t.expect("`mab_detect`: fps 0", INVALID_VALUE, s, e);
    let s = run(&p, None, 120, 31, None, f64::NAN, &o, e);
    t.expect("`mab_detect`: fps NaN", INVALID_VALUE, s, e);
    let p5: Vec<f32> = p.chunks(93).flat_map(|f| f[..15].to_vec()).collect();
    let s = run(&p5, None, 120, 5, None, 120.0, &o, e);
    t.expect("`mab_detect`: 5 points and no parents", NULL_ARGUMENT, s, e);
    let s = run(&p5, None, 120, 5, Some(&[-1, 0, 1, 2, 9]), 120.0, &o, e);
    t.expect(
        "`mab_detect`: a parent index out of range",
        INVALID_VALUE,
        s,
        e,
    );
    let s = run(&p5, None, 120, 5, Some(&[-1, 0, 1]), 120.0, &o, e);
    t.expect("`mab_detect`: 3 parents for 5 points", BAD_SHAPE, s, e);
    let s = run(
        &p,
        None,
        120,
        31,
        None,
        120.0,
        &DetectOptions {
            frozen_min_frames: 1,
            ..o
        },
        e,
    );
    t.expect("`mab_detect`: `frozen_min_frames` 1", INVALID_VALUE, s, e);
    let s = run(
        &p,
        None,
        120,
        31,
        None,
        120.0,
        &DetectOptions {
            spike_threshold: f64::NAN,
            ..o
        },
        e,
    );
    t.expect("`mab_detect`: `spike_threshold` NaN", INVALID_VALUE, s, e);
    let s = run(&p, None, usize::MAX / 2, 31, None, 120.0, &o, e);
    t.expect("`mab_detect`: `frames` = SIZE_MAX/2", BAD_SHAPE, s, e);
    let get = f!(mab_ranges_get: fn(H, usize, *mut Range, *mut c_char, usize) -> Status);
    let mut h: H = null_mut();
    assert_eq!(
        unsafe {
            detect(
                p.as_ptr(),
                p.len(),
                null(),
                0,
                120,
                31,
                null(),
                0,
                120.0,
                &o,
                &mut h,
                e.p(),
                e.len(),
            )
        },
        OK
    );
    let mut r = Range::default();
    let s = unsafe { get(h, usize::MAX, &mut r, e.p(), e.len()) };
    t.expect("`mab_ranges_get`: index SIZE_MAX", BAD_SHAPE, s, e);
    unsafe { free(h) };
}

struct RepairCase<'a> {
    model: H,
    skel: H,
    r: &'a [f32],
    tr: &'a [f32],
    m: &'a [u8],
    frames: usize,
    map: Option<&'a [i32]>,
    o: RepairOptions,
}

impl RepairCase<'_> {
    fn run(&self, e: &mut Err) -> Status {
        let mut h: H = null_mut();
        let (mp, ml) = self.map.map_or((null(), 0), |m| (m.as_ptr(), m.len()));
        let s = unsafe {
            repair_fn()(
                self.model,
                self.skel,
                self.r.as_ptr(),
                self.r.len(),
                self.tr.as_ptr(),
                self.tr.len(),
                self.m.as_ptr(),
                self.m.len(),
                self.frames,
                mp,
                ml,
                &self.o,
                &mut h,
                e.p(),
                e.len(),
            )
        };
        if s == OK {
            unsafe { f!(mab_repair_result_free: fn(H))(h) };
        } else {
            assert!(h.is_null(), "no result on failure");
        }
        s
    }
}

fn repair_cases(t: &mut Table, e: &mut Err, model: H) {
    let take = repair_take(90);
    let mask = repair_mask(&take);
    let ro = repair_defaults();
    let base = RepairCase {
        model: null_mut(),
        skel: take.skel.0,
        r: &take.rotations,
        tr: &take.translations,
        m: &mask,
        frames: take.frames,
        map: None,
        o: ro,
    };
    assert_eq!(base.run(e), OK, "{}", e.text());
    let j = take.joints;
    let s = RepairCase {
        r: &[],
        tr: &[],
        m: &[],
        frames: 0,
        ..base
    }
    .run(e);
    t.expect("`mab_repair`: zero frames", BAD_SHAPE, s, e);
    let mut m1 = vec![1u8; j];
    m1[19] = 0;
    let s = RepairCase {
        r: &take.rotations[..j * 4],
        tr: &take.translations[..3],
        m: &m1,
        frames: 1,
        ..base
    }
    .run(e);
    t.expect("`mab_repair`: one frame, one joint masked", OK, s, e);
    let mut nan = take.rotations.clone();
    nan[4 * (10 * j + 3)] = f32::NAN;
    let s = RepairCase { r: &nan, ..base }.run(e);
    t.expect("`mab_repair`: NaN in a rotation", INVALID_VALUE, s, e);
    let mut inf = take.translations.clone();
    inf[1] = f32::INFINITY;
    let s = RepairCase { tr: &inf, ..base }.run(e);
    t.expect("`mab_repair`: Inf in a translation", INVALID_VALUE, s, e);
    let mut zero = take.rotations.clone();
    zero[4 * (10 * j + 3)..4 * (10 * j + 4)].fill(0.0);
    let s = RepairCase { r: &zero, ..base }.run(e);
    t.expect("`mab_repair`: a zero quaternion", INVALID_VALUE, s, e);
    let all = vec![0u8; mask.len()];
    let s = RepairCase { m: &all, ..base }.run(e);
    t.expect(
        "`mab_repair`: every joint masked in every frame",
        NOTHING_OBSERVED,
        s,
        e,
    );
    let mut two = mask.clone();
    two[5] = 2;
    let s = RepairCase { m: &two, ..base }.run(e);
    t.expect("`mab_repair`: a mask value of 2", INVALID_VALUE, s, e);
    let s = RepairCase {
        r: &take.rotations[..take.rotations.len() - 4],
        ..base
    }
    .run(e);
    t.expect("`mab_repair`: rotations one joint short", BAD_SHAPE, s, e);
    let s = RepairCase {
        tr: &take.translations[..3],
        ..base
    }
    .run(e);
    t.expect(
        "`mab_repair`: translations for one frame of 90",
        BAD_SHAPE,
        s,
        e,
    );
    let s = RepairCase {
        m: &mask[..mask.len() - 1],
        ..base
    }
    .run(e);
    t.expect("`mab_repair`: mask one element short", BAD_SHAPE, s, e);
    let s = RepairCase {
        frames: usize::MAX / 3,
        ..base
    }
    .run(e);
    t.expect("`mab_repair`: `frames` = SIZE_MAX/3", BAD_SHAPE, s, e);
    let net = RepairOptions {
        fill: FillOptions {
            method: 3,
            ..ro.fill
        },
        ..ro
    };
    let s = RepairCase { o: net, ..base }.run(e);
    t.expect(
        "`mab_repair`: `MAB_METHOD_MAB` without a model",
        MODEL_REQUIRED,
        s,
        e,
    );
    let short: Vec<i32> = (0..30).collect();
    let s = RepairCase {
        model,
        o: net,
        map: Some(&short),
        ..base
    }
    .run(e);
    t.expect(
        "`mab_repair` (network): a joint map of 30 for a 31-joint model",
        BAD_SHAPE,
        s,
        e,
    );
    let mut far: Vec<i32> = (0..31).collect();
    far[4] = 1000;
    let s = RepairCase {
        model,
        o: net,
        map: Some(&far),
        ..base
    }
    .run(e);
    t.expect(
        "`mab_repair` (network): a joint map entry past the rig's points",
        UNKNOWN_JOINT,
        s,
        e,
    );
    let nowhere = vec![-1i32; 31];
    let s = RepairCase {
        model,
        o: net,
        map: Some(&nowhere),
        ..base
    }
    .run(e);
    t.expect(
        "`mab_repair` (network): a caller joint map of all -1",
        UNKNOWN_JOINT,
        s,
        e,
    );
    let bad = RepairOptions {
        fill: FillOptions {
            fps: -1.0,
            ..ro.fill
        },
        ..ro
    };
    let s = RepairCase { o: bad, ..base }.run(e);
    t.expect("`mab_repair`: fps -1", INVALID_VALUE, s, e);

    // A rig the model does not know: three joints named nothing like CMU's.
    let names = [c("a"), c("b"), c("c")];
    let ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
    let offsets = [0.0f32, 1.0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.3, 0.0];
    let mut sk: H = null_mut();
    let s = unsafe {
        f!(mab_skeleton_new: fn(*const *const c_char, usize, *const i32, usize, *const f32, usize, *const f32, usize, *const f32, usize, *mut H, *mut c_char, usize) -> Status)(
            ptrs.as_ptr(),
            3,
            [-1i32, 0, 1].as_ptr(),
            3,
            offsets.as_ptr(),
            9,
            null(),
            0,
            null(),
            0,
            &mut sk,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK, "{}", e.text());
    let sk = Owned(sk, f!(mab_skeleton_free: fn(H)));
    let r3: Vec<f32> = (0..30 * 3).flat_map(|_| [1.0f32, 0.0, 0.0, 0.0]).collect();
    let tr3 = vec![0f32; 30 * 3];
    let mut m3 = vec![1u8; 30 * 3];
    m3[10 * 3 + 2] = 0;
    let small = RepairCase {
        model: null_mut(),
        skel: sk.0,
        r: &r3,
        tr: &tr3,
        m: &m3,
        frames: 30,
        map: None,
        o: ro,
    };
    assert_eq!(small.run(e), OK, "{}", e.text());
    let s = RepairCase {
        model,
        o: net,
        ..small
    }
    .run(e);
    t.expect(
        "`mab_repair` (network): a 3-joint rig the built-in maps do not know",
        UNKNOWN_JOINT,
        s,
        e,
    );
    let map_fn = f!(mab_skeleton_map: fn(H, H, *mut i32, usize, *mut c_char, usize) -> Status);
    let mut map = [7i32; 32];
    let s = unsafe { map_fn(model, sk.0, map.as_mut_ptr(), 31, e.p(), e.len()) };
    t.expect(
        "`mab_skeleton_map`: a 3-joint rig the built-in maps do not know",
        UNKNOWN_JOINT,
        s,
        e,
    );
    assert!(map.iter().all(|m| *m == 7), "nothing written on failure");
    let s = unsafe { map_fn(model, take.skel.0, map.as_mut_ptr(), 30, e.p(), e.len()) };
    t.expect(
        "`mab_skeleton_map`: 30 slots for a 31-joint model",
        BAD_SHAPE,
        s,
        e,
    );
    let s = unsafe {
        map_fn(
            null_mut(),
            take.skel.0,
            map.as_mut_ptr(),
            32,
            e.p(),
            e.len(),
        )
    };
    t.expect("`mab_skeleton_map` (CMU joints): 32 slots", BAD_SHAPE, s, e);
}

/// `mab_skeleton_positions` and `mab_detect_poses` on CMU 02_01's arrays, bent out of shape.
fn rig_cases(t: &mut Table, e: &mut Err) {
    let take = repair_take(60);
    let (frames, joints) = (take.frames, take.joints);
    let points = 31;
    let (r, tr) = (&take.rotations, &take.translations);
    let positions = |r: &[f32], tr: &[f32], frames: usize, out_len: usize, e: &mut Err| {
        let mut out = vec![7f32; out_len];
        let s = unsafe {
            skeleton_positions_fn()(
                take.skel.0,
                r.as_ptr(),
                r.len(),
                tr.as_ptr(),
                tr.len(),
                frames,
                out.as_mut_ptr(),
                out.len(),
                e.p(),
                e.len(),
            )
        };
        if s != OK {
            assert!(out.iter().all(|v| *v == 7.0), "outputs written on failure");
        }
        s
    };
    let n = frames * points * 3;
    let s = positions(&[], &[], 0, 0, e);
    t.expect("`mab_skeleton_positions`: zero frames", BAD_SHAPE, s, e);
    let s = positions(&r[..joints * 4], &tr[..3], 1, points * 3, e);
    t.expect("`mab_skeleton_positions`: one frame", OK, s, e);
    let s = positions(&r[..r.len() - 4], tr, frames, n, e);
    t.expect(
        "`mab_skeleton_positions`: rotations one joint short",
        BAD_SHAPE,
        s,
        e,
    );
    let s = positions(r, tr, frames, n - 3, e);
    t.expect(
        "`mab_skeleton_positions`: `out_positions` one point short",
        BAD_SHAPE,
        s,
        e,
    );
    let mut zero = r.clone();
    zero[(10 * joints + 5) * 4..(10 * joints + 6) * 4].fill(0.0);
    let s = positions(&zero, tr, frames, n, e);
    t.expect(
        "`mab_skeleton_positions`: a zero quaternion",
        INVALID_VALUE,
        s,
        e,
    );
    let mut inf = tr.clone();
    inf[3 * 20 + 1] = f32::INFINITY;
    let s = positions(r, &inf, frames, n, e);
    t.expect(
        "`mab_skeleton_positions`: Inf in a translation",
        INVALID_VALUE,
        s,
        e,
    );

    let free = f!(mab_ranges_free: fn(H));
    let detect = |r: &[f32],
                  tr: &[f32],
                  keyed: Option<&[u8]>,
                  frames: usize,
                  fps: f64,
                  o: &DetectOptions,
                  e: &mut Err| {
        let mut h: H = null_mut();
        let (kp, kl) = keyed.map_or((null(), 0), |k| (k.as_ptr(), k.len()));
        let s = unsafe {
            detect_poses_fn()(
                take.skel.0,
                r.as_ptr(),
                r.len(),
                tr.as_ptr(),
                tr.len(),
                kp,
                kl,
                frames,
                fps,
                o,
                &mut h,
                e.p(),
                e.len(),
            )
        };
        if s == OK {
            unsafe { free(h) };
        } else {
            assert!(h.is_null());
        }
        s
    };
    let o = detect_defaults();
    let keyed = vec![1u8; frames * joints];
    let s = detect(&[], &[], None, 0, 120.0, &o, e);
    t.expect("`mab_detect_poses`: zero frames", BAD_SHAPE, s, e);
    let s = detect(&r[..joints * 4], &tr[..3], None, 1, 120.0, &o, e);
    t.expect("`mab_detect_poses`: one frame", OK, s, e);
    let s = detect(r, tr, Some(&keyed[..keyed.len() - 1]), frames, 120.0, &o, e);
    t.expect(
        "`mab_detect_poses`: `keyed` one entry short",
        BAD_SHAPE,
        s,
        e,
    );
    let mut two = keyed.clone();
    two[3 * joints + 7] = 2;
    let s = detect(r, tr, Some(&two), frames, 120.0, &o, e);
    t.expect(
        "`mab_detect_poses`: a `keyed` value of 2",
        INVALID_VALUE,
        s,
        e,
    );
    let none = vec![0u8; frames * joints];
    let s = detect(r, tr, Some(&none), frames, 120.0, &o, e);
    t.expect("`mab_detect_poses`: no joint keyed anywhere", OK, s, e);
    let s = detect(r, tr, None, frames, 0.0, &o, e);
    t.expect("`mab_detect_poses`: fps 0", INVALID_VALUE, s, e);
    let bad = DetectOptions {
        frozen_min_frames: 1,
        ..o
    };
    let s = detect(r, tr, None, frames, 120.0, &bad, e);
    t.expect(
        "`mab_detect_poses`: `frozen_min_frames` 1",
        INVALID_VALUE,
        s,
        e,
    );
    let mut nan = r.clone();
    nan[(4 * joints + 2) * 4 + 1] = f32::NAN;
    let s = detect(&nan, tr, None, frames, 120.0, &o, e);
    t.expect("`mab_detect_poses`: NaN in a rotation", INVALID_VALUE, s, e);
}

fn skeleton_cases(t: &mut Table, e: &mut Err) {
    let new: SkeletonNew = f!(mab_skeleton_new: fn(*const *const c_char, usize, *const i32, usize, *const f32, usize, *const f32, usize, *const f32, usize, *mut H, *mut c_char, usize) -> Status);
    let free = f!(mab_skeleton_free: fn(H));
    let call =
        |names: &[&[u8]], parents: &[i32], offsets: &[f32], rots: Option<&[f32]>, e: &mut Err| {
            let owned: Vec<Vec<u8>> = names.iter().map(|n| [*n, b"\0"].concat()).collect();
            let ptrs: Vec<*const c_char> =
                owned.iter().map(|n| n.as_ptr() as *const c_char).collect();
            let (rp, rl) = rots.map_or((null(), 0), |r| (r.as_ptr(), r.len()));
            let mut h: H = null_mut();
            let s = unsafe {
                new(
                    ptrs.as_ptr(),
                    names.len(),
                    parents.as_ptr(),
                    parents.len(),
                    offsets.as_ptr(),
                    offsets.len(),
                    rp,
                    rl,
                    null(),
                    0,
                    &mut h,
                    e.p(),
                    e.len(),
                )
            };
            if s == OK {
                unsafe { free(h) };
            }
            s
        };
    let off = [0.0f32, 1.0, 0.0, 0.1, 0.0, 0.0, 0.0, -0.4, 0.0];
    let abc: [&[u8]; 3] = [b"hips", b"thigh", b"shin"];
    assert_eq!(call(&abc, &[-1, 0, 1], &off, None, e), OK, "{}", e.text());
    let s = call(&[], &[], &[], None, e);
    t.expect("`mab_skeleton_new`: zero joints", BAD_SHAPE, s, e);
    let s = call(&abc[..1], &[-1], &off[..3], None, e);
    t.expect("`mab_skeleton_new`: one joint", OK, s, e);
    let s = call(&[b"hips", b"hips", b"shin"], &[-1, 0, 1], &off, None, e);
    t.expect("`mab_skeleton_new`: a repeated name", INVALID_VALUE, s, e);
    let s = call(&[b"hips", b"", b"shin"], &[-1, 0, 1], &off, None, e);
    t.expect("`mab_skeleton_new`: an empty name", INVALID_VALUE, s, e);
    let s = call(&[b"hips", b"\xff\xfe", b"shin"], &[-1, 0, 1], &off, None, e);
    t.expect(
        "`mab_skeleton_new`: a name that is not UTF-8",
        INVALID_VALUE,
        s,
        e,
    );
    let s = call(&abc, &[-1, 2, 1], &off, None, e);
    t.expect(
        "`mab_skeleton_new`: a parent after its child",
        INVALID_VALUE,
        s,
        e,
    );
    let s = call(&abc, &[0, 0, 1], &off, None, e);
    t.expect(
        "`mab_skeleton_new`: a root whose parent is not -1",
        INVALID_VALUE,
        s,
        e,
    );
    let s = call(&abc, &[-1, 0, -7], &off, None, e);
    t.expect("`mab_skeleton_new`: parent -7", INVALID_VALUE, s, e);
    let mut nan = off;
    nan[4] = f32::NAN;
    let s = call(&abc, &[-1, 0, 1], &nan, None, e);
    t.expect("`mab_skeleton_new`: NaN in an offset", INVALID_VALUE, s, e);
    let rots = [
        1.0f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0,
    ];
    let s = call(&abc, &[-1, 0, 1], &off, Some(&rots), e);
    t.expect(
        "`mab_skeleton_new`: a zero rest quaternion",
        INVALID_VALUE,
        s,
        e,
    );
    let s = call(&abc, &[-1, 0, 1], &off[..8], None, e);
    t.expect(
        "`mab_skeleton_new`: offsets one element short",
        BAD_SHAPE,
        s,
        e,
    );
    let s = call(&abc, &[-1, 0], &off, None, e);
    t.expect(
        "`mab_skeleton_new`: 2 parents for 3 joints",
        BAD_SHAPE,
        s,
        e,
    );
    let s = call(&abc, &[-1, 0, 1], &off, Some(&rots[..8]), e);
    t.expect(
        "`mab_skeleton_new`: rest orientations for 2 of 3 joints",
        BAD_SHAPE,
        s,
        e,
    );
}

fn trainer_cases(t: &mut Table, e: &mut Err, model: H) {
    let new = trainer_new_fn();
    let add = add_clip_fn();
    let run = run_fn();
    let free = f!(mab_trainer_free: fn(H));
    let o = quick_train(1, 1);
    let tr = trainer(model, &o);
    let p = positions(100);
    let v = vec![1u8; 100 * 31];
    let add_to = |p: &[f32], v: &[u8], frames: usize, fps: f64, e: &mut Err| unsafe {
        add(
            tr.0,
            p.as_ptr(),
            p.len(),
            v.as_ptr(),
            v.len(),
            frames,
            fps,
            e.p(),
            e.len(),
        )
    };
    let s = add_to(&[], &[], 0, 120.0, e);
    t.expect("`mab_trainer_add_clip`: zero frames", BAD_SHAPE, s, e);
    let s = add_to(&p[..93], &v[..31], 1, 120.0, e);
    t.expect(
        "`mab_trainer_add_clip`: one frame (kept, too short to use)",
        OK,
        s,
        e,
    );
    let mut nan = p.clone();
    nan[50] = f32::NAN;
    let s = add_to(&nan, &v, 100, 120.0, e);
    t.expect(
        "`mab_trainer_add_clip`: NaN in a valid entry",
        INVALID_VALUE,
        s,
        e,
    );
    let s = add_to(&p, &vec![0u8; v.len()], 100, 120.0, e);
    t.expect(
        "`mab_trainer_add_clip`: all-missing mask",
        NOTHING_OBSERVED,
        s,
        e,
    );
    let s = add_to(&p, &v[..v.len() - 31], 100, 120.0, e);
    t.expect(
        "`mab_trainer_add_clip`: mask for 99 of 100 frames",
        BAD_SHAPE,
        s,
        e,
    );
    let p5: Vec<f32> = p.chunks(93).flat_map(|f| f[..15].to_vec()).collect();
    let s = add_to(&p5, &vec![1u8; 500], 100, 120.0, e);
    t.expect(
        "`mab_trainer_add_clip`: 5 joints for a 31-joint trainer",
        BAD_SHAPE,
        s,
        e,
    );
    let s = add_to(&p, &v, 100, f64::INFINITY, e);
    t.expect("`mab_trainer_add_clip`: fps +Inf", INVALID_VALUE, s, e);
    let s = add_to(&p, &v, usize::MAX / 2, 120.0, e);
    t.expect(
        "`mab_trainer_add_clip`: `frames` = SIZE_MAX/2",
        BAD_SHAPE,
        s,
        e,
    );

    // Trainers that cannot be made, or have nothing to train on.
    let mut h: H = null_mut();
    let names = [c("a"), c("b")];
    let ptrs: Vec<*const c_char> = names.iter().map(|n| n.as_ptr()).collect();
    let s = unsafe {
        new(
            model,
            ptrs.as_ptr(),
            0,
            [-1i32].as_ptr(),
            0,
            null(),
            &o,
            &mut h,
            e.p(),
            e.len(),
        )
    };
    t.expect(
        "`mab_trainer_new`: a joint set of zero joints",
        BAD_SHAPE,
        s,
        e,
    );
    let s = unsafe {
        new(
            model,
            ptrs.as_ptr(),
            2,
            [-1i32].as_ptr(),
            1,
            null(),
            &o,
            &mut h,
            e.p(),
            e.len(),
        )
    };
    t.expect("`mab_trainer_new`: 1 parent for 2 joints", BAD_SHAPE, s, e);
    let s = unsafe {
        new(
            model,
            ptrs.as_ptr(),
            2,
            [-1i32, 0].as_ptr(),
            2,
            null(),
            &o,
            &mut h,
            e.p(),
            e.len(),
        )
    };
    t.expect(
        "`mab_trainer_new`: a new 2-joint set without a layout",
        NULL_ARGUMENT,
        s,
        e,
    );
    let ln = [c("a"), c("b"), c("b"), c("nohead"), c("b"), c("b")];
    let layout = LayoutNames {
        root: ln[0].as_ptr(),
        left_shoulder: ln[1].as_ptr(),
        right_shoulder: ln[2].as_ptr(),
        head: ln[3].as_ptr(),
        left_foot: ln[4].as_ptr(),
        right_foot: ln[5].as_ptr(),
    };
    let s = unsafe {
        new(
            model,
            ptrs.as_ptr(),
            2,
            [-1i32, 0].as_ptr(),
            2,
            &layout,
            &o,
            &mut h,
            e.p(),
            e.len(),
        )
    };
    t.expect(
        "`mab_trainer_new`: a layout naming a joint the set lacks",
        UNKNOWN_JOINT,
        s,
        e,
    );
    for (what, bad) in [
        ("epochs 0", TrainOptions { epochs: 0, ..o }),
        ("batch 0", TrainOptions { batch: 0, ..o }),
        (
            "learning rate -1",
            TrainOptions {
                learning_rate: -1.0,
                ..o
            },
        ),
        (
            "learning rate NaN",
            TrainOptions {
                learning_rate: f64::NAN,
                ..o
            },
        ),
        ("lambda 1.5", TrainOptions { lambda: 1.5, ..o }),
    ] {
        let s = unsafe {
            new(
                model,
                null(),
                0,
                null(),
                0,
                null(),
                &bad,
                &mut h,
                e.p(),
                e.len(),
            )
        };
        t.expect(format!("`mab_trainer_new`: {what}"), INVALID_VALUE, s, e);
    }
    assert!(h.is_null());
    let s = unsafe {
        new(
            model,
            null(),
            0,
            null(),
            0,
            null(),
            &o,
            &mut h,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK);
    let empty = Owned(h, free);
    let mut out: H = null_mut();
    let s = unsafe { run(empty.0, None, null_mut(), &mut out, e.p(), e.len()) };
    t.expect("`mab_trainer_run`: no clips", NOTHING_OBSERVED, s, e);
    let short = positions(20);
    let s = unsafe {
        add(
            empty.0,
            short.as_ptr(),
            short.len(),
            v.as_ptr(),
            20 * 31,
            20,
            120.0,
            e.p(),
            e.len(),
        )
    };
    assert_eq!(s, OK);
    let s = unsafe { run(empty.0, None, null_mut(), &mut out, e.p(), e.len()) };
    t.expect(
        "`mab_trainer_run`: only a 20-frame clip (shorter than the 32-frame window)",
        NOTHING_OBSERVED,
        s,
        e,
    );
    assert!(out.is_null());
}

fn string_cases(t: &mut Table, e: &mut Err, model: H) {
    let name = f!(mab_model_joint_name: fn(H, usize, *mut c_char, usize, *mut usize, *mut c_char, usize) -> Status);
    let mut len = 0usize;
    let mut buf = [0x55 as c_char; 8];
    let s = unsafe { name(model, 0, null_mut(), 0, &mut len, e.p(), e.len()) };
    t.expect(
        "`mab_model_joint_name`: `buf` NULL, `buf_len` 0 (length query)",
        OK,
        s,
        e,
    );
    assert_eq!(len, 4, "root");
    let s = unsafe { name(model, 0, buf.as_mut_ptr(), 4, &mut len, e.p(), e.len()) };
    t.expect(
        "`mab_model_joint_name`: a buffer one byte short of the NUL",
        BUFFER_TOO_SMALL,
        s,
        e,
    );
    assert!(buf.iter().all(|b| *b == 0x55), "nothing written");
    let s = unsafe { name(model, 0, null_mut(), 0, null_mut(), e.p(), e.len()) };
    t.expect(
        "`mab_model_joint_name`: `buf` and `out_len` both NULL",
        NULL_ARGUMENT,
        s,
        e,
    );
    let s = unsafe { name(model, 31, buf.as_mut_ptr(), 8, null_mut(), e.p(), e.len()) };
    t.expect(
        "`mab_model_joint_name`: index 31 of 31",
        UNKNOWN_JOINT,
        s,
        e,
    );
    let s = unsafe {
        name(
            model,
            usize::MAX,
            buf.as_mut_ptr(),
            8,
            null_mut(),
            e.p(),
            e.len(),
        )
    };
    t.expect(
        "`mab_model_joint_name`: index SIZE_MAX",
        UNKNOWN_JOINT,
        s,
        e,
    );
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
    std::fs::create_dir_all(&dir).unwrap();
    let s = read_status(&dir.join("missing.bvh"), None, &mut e);
    t.expect("a file that does not exist", IO, s, &e);
    let sub = dir.join("folder.bvh");
    std::fs::create_dir_all(&sub).unwrap();
    let s = read_status(&sub, None, &mut e);
    t.expect("a folder named `.bvh`", IO, s, &e);
    let empty = dir.join("empty.bvh");
    std::fs::write(&empty, "").unwrap();
    let s = read_status(&empty, None, &mut e);
    t.expect("an empty `.bvh`", PARSE, s, &e);
    let binary = dir.join("binary.bvh");
    std::fs::write(&binary, (0..=255u8).cycle().take(4096).collect::<Vec<u8>>()).unwrap();
    let s = read_status(&binary, None, &mut e);
    t.expect("4 KiB of binary bytes named `.bvh`", PARSE, s, &e);
    let other = dir.join("take.txt");
    std::fs::write(&other, "HIERARCHY\n").unwrap();
    let s = read_status(&other, None, &mut e);
    t.expect("a `.txt` file (neither BVH nor AMC)", INVALID_VALUE, s, &e);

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
    for (what, cut) in bvh_cuts(&short) {
        let p = dir.join("cut.bvh");
        std::fs::write(&p, &short.as_bytes()[..cut]).unwrap();
        let s = read_status(&p, None, &mut e);
        t.expect(format!("CMU 131_01 (20 frames) cut {what}"), PARSE, s, &e);
    }
    // A cut inside the last number leaves a shorter number: a valid file no reader can tell
    // from the whole one.
    let p = dir.join("cut.bvh");
    std::fs::write(&p, &short.as_bytes()[..short.len() - 2]).unwrap();
    let s = read_status(&p, None, &mut e);
    t.expect(
        "CMU 131_01 (20 frames) cut one byte before the end (inside the last number)",
        OK,
        s,
        &e,
    );
    let more = dir.join("more.bvh");
    std::fs::write(&more, short.replace("Frames: 20", "Frames: 21")).unwrap();
    let s = read_status(&more, None, &mut e);
    t.expect("`Frames: 21` over 20 frame lines", PARSE, s, &e);
    let fewer = dir.join("fewer.bvh");
    std::fs::write(&fewer, short.replace("Frames: 20", "Frames: 19")).unwrap();
    let s = read_status(&fewer, None, &mut e);
    t.expect("`Frames: 19` over 20 frame lines", PARSE, s, &e);
    for word in ["nan", "inf", "1e400"] {
        let mut lines: Vec<String> = short.lines().map(String::from).collect();
        let n = lines.len();
        let mut vals: Vec<String> = lines[n - 5].split_whitespace().map(String::from).collect();
        vals[4] = word.into();
        lines[n - 5] = vals.join(" ");
        let p = dir.join(format!("{word}.bvh"));
        std::fs::write(&p, lines.join("\n") + "\n").unwrap();
        let s = read_status(&p, None, &mut e);
        t.expect(
            format!("a channel value `{word}` in frame 16"),
            PARSE,
            s,
            &e,
        );
    }
    let zero_time = dir.join("zero_time.bvh");
    let ft = &short[short.find("Frame Time:").unwrap()..body_start];
    std::fs::write(&zero_time, short.replacen(ft, "Frame Time: 0\n", 1)).unwrap();
    let s = read_status(&zero_time, None, &mut e);
    t.expect("`Frame Time: 0`", PARSE, s, &e);

    // ASF/AMC.
    let asf = data().join("cmu/subjects/02/02.asf");
    let asf_text = std::fs::read_to_string(&asf).unwrap();
    let amc_text = std::fs::read_to_string(amc_path()).unwrap();
    let cut_asf = dir.join("cut.asf");
    std::fs::write(&cut_asf, &asf_text[..asf_text.find(":hierarchy").unwrap()]).unwrap();
    let amc = dir.join("02_01.amc");
    std::fs::write(&amc, &amc_text).unwrap();
    let s = read_status(&amc, Some(&cut_asf), &mut e);
    t.expect("CMU 02.asf cut before `:hierarchy`", PARSE, s, &e);
    let s = read_status(&amc, None, &mut e);
    t.expect(
        "an `.amc` without its `.asf` beside it",
        INVALID_VALUE,
        s,
        &e,
    );
    let frame3 = amc_text
        .find("\n3\r\n")
        .or_else(|| amc_text.find("\n3\n"))
        .unwrap()
        + 1;
    let cut_amc = dir.join("cut.amc");
    std::fs::write(&cut_amc, &amc_text[..frame3 + 40]).unwrap();
    let s = read_status(&cut_amc, Some(&asf), &mut e);
    t.expect("CMU 02_01.amc cut inside frame 3", PARSE, s, &e);
    let unknown = dir.join("unknown.amc");
    std::fs::write(&unknown, amc_text.replacen("lfemur", "lfemurx", 1)).unwrap();
    let s = read_status(&unknown, Some(&asf), &mut e);
    t.expect("an `.amc` naming a bone the `.asf` lacks", PARSE, s, &e);
    let nan_amc = dir.join("nan.amc");
    let line = amc_text.lines().find(|l| l.starts_with("lfemur")).unwrap();
    std::fs::write(&nan_amc, amc_text.replacen(line, "lfemur NaN 0 0", 1)).unwrap();
    let s = read_status(&nan_amc, Some(&asf), &mut e);
    t.expect("an `.amc` angle `NaN`", PARSE, s, &e);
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
    // Representative messages for the three regions.
    let mut one = bytes.to_vec();
    one[7] ^= 0x80;
    let s = load_status(&one, &mut e);
    t.expect(
        "`mab_model_load_bytes`: the top bit of the header length set (a 2⁶³-byte header)",
        CORRUPT_MODEL,
        s,
        &e,
    );
    let mut one = bytes.to_vec();
    one[header_end + 100] ^= 0x01;
    let s = load_status(&one, &mut e);
    t.expect(
        "`mab_model_load_bytes`: bit 0 of tensor data byte 100 flipped",
        CORRUPT_MODEL,
        s,
        &e,
    );
    let mut padded = bytes.to_vec();
    padded.extend_from_slice(&[0u8; 16]);
    let s = load_status(&padded, &mut e);
    t.expect(
        "`mab_model_load_bytes`: 16 zero bytes appended",
        CORRUPT_MODEL,
        s,
        &e,
    );
    let mut huge = bytes.to_vec();
    huge[..8].copy_from_slice(&(bytes.len() as u64 * 4).to_le_bytes());
    let s = load_status(&huge, &mut e);
    t.expect(
        "`mab_model_load_bytes`: a header length 4× the file",
        CORRUPT_MODEL,
        s,
        &e,
    );
    let s = load_status(b"{\"__metadata__\":{}}", &mut e);
    t.expect(
        "`mab_model_load_bytes`: a JSON object, no container",
        CORRUPT_MODEL,
        s,
        &e,
    );
    let bare = {
        let json = b"{}      ";
        let mut v = (json.len() as u64).to_le_bytes().to_vec();
        v.extend_from_slice(json);
        v
    };
    let s = load_status(&bare, &mut e);
    t.expect(
        "`mab_model_load_bytes`: a valid safetensors file with no tensors nor metadata",
        CORRUPT_MODEL,
        s,
        &e,
    );

    // A forged file that passes the container and checksum checks: a NaN weight, planted in
    // the bytes (saving refuses one) and sealed with a recomputed checksum.
    {
        use mab_model::modelfile;
        let header = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut forged = bytes.to_vec();
        // The first tensor's data starts right after the header. 0x7fc00000 little-endian is
        // an f32 NaN, and read as two f16 values its second one is a NaN too.
        forged[8 + header..8 + header + 4].copy_from_slice(&[0x00, 0x00, 0xc0, 0x7f]);
        let forged = modelfile::reseal(&forged).unwrap();
        let s = load_status(&forged, &mut e);
        t.expect(
            "`mab_model_load_bytes`: a NaN weight under a valid checksum",
            CORRUPT_MODEL,
            s,
            &e,
        );
    }

    // Files on disk.
    let load_file =
        f!(mab_model_load_file: fn(*const c_char, *mut H, *mut c_char, usize) -> Status);
    let file_status = |p: &Path, e: &mut Err| {
        let cp = cpath(p);
        let mut h: H = null_mut();
        let s = unsafe { load_file(cp.as_ptr(), &mut h, e.p(), e.len()) };
        if s == OK {
            unsafe { model_free()(h) };
        }
        s
    };
    let cut = scratch().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let s = file_status(&cut, &mut e);
    t.expect(
        "`mab_model_load_file`: a third of the tiny model",
        CORRUPT_MODEL,
        s,
        &e,
    );
    let s = file_status(&scratch().join("absent.safetensors"), &mut e);
    t.expect("`mab_model_load_file`: no such file", IO, s, &e);
    let s = file_status(scratch(), &mut e);
    t.expect("`mab_model_load_file`: a folder", IO, s, &e);
    let s = file_status(&amc_path(), &mut e);
    t.expect("`mab_model_load_file`: a mocap file", CORRUPT_MODEL, s, &e);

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
    let case = FillCase {
        model,
        p: &p,
        m: &m,
        frames: 120,
        points: 31,
        parents: None,
        o,
        out_len: None,
    };
    let mut e = Err::new();
    let (s, out, _) = case.run(&mut e);
    assert_eq!(s, OK, "{}", e.text());
    out.iter().map(|v| v.to_bits()).collect()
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
    let run = run_fn();
    let mut e = Err::new();
    // A finished run first, for comparison with the runs after cancelled ones.
    let mut out: H = null_mut();
    let mut all = Stop {
        at: (9, 9),
        seen: Vec::new(),
    };
    let s = unsafe {
        run(
            tr.0,
            Some(stop_at),
            &mut all as *mut Stop as *mut c_void,
            &mut out,
            e.p(),
            e.len(),
        )
    };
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
        let mut stop = Stop {
            at,
            seen: Vec::new(),
        };
        // A caller's value in `out`: it must survive the cancelled run.
        let sentinel = 0x5eed as H;
        let mut out: H = sentinel;
        let s = unsafe {
            run(
                tr.0,
                Some(stop_at),
                &mut stop as *mut Stop as *mut c_void,
                &mut out,
                e.p(),
                e.len(),
            )
        };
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
    let mut stop = Stop {
        at: (9, 9),
        seen: Vec::new(),
    };
    let mut out: H = null_mut();
    let s = unsafe {
        run(
            tr.0,
            Some(stop_at),
            &mut stop as *mut Stop as *mut c_void,
            &mut out,
            e.p(),
            e.len(),
        )
    };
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
            let (before, t0) = reset_peak();
            let s = unsafe {
                fill_fn()(
                    null_mut(),
                    p.as_ptr(),
                    p.len(),
                    m.as_ptr(),
                    m.len(),
                    MILLION,
                    31,
                    null(),
                    0,
                    &o,
                    op.as_mut_ptr(),
                    op.len(),
                    of.as_mut_ptr(),
                    of.len(),
                    null_mut(),
                    0,
                    e.p(),
                    e.len(),
                )
            };
            let secs = t0.elapsed().as_secs_f64();
            assert_eq!(
                of.iter().filter(|f| **f == 1).count(),
                1000 * 30 * 3,
                "{}",
                e.text()
            );
            (s, secs, before, vm_kib("VmHWM:"))
        }
        "detect" => {
            let mut p = positions(MILLION);
            p[3 * (500_000 * 31 + 20)] += 0.06;
            caller = 4 * p.len();
            let (before, t0) = reset_peak();
            let mut h: H = null_mut();
            let s = unsafe {
                f!(mab_detect: fn(*const f32, usize, *const u8, usize, usize, usize, *const i32, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status)(
                    p.as_ptr(),
                    p.len(),
                    null(),
                    0,
                    MILLION,
                    31,
                    null(),
                    0,
                    120.0,
                    null(),
                    &mut h,
                    e.p(),
                    e.len(),
                )
            };
            let secs = t0.elapsed().as_secs_f64();
            let peak = vm_kib("VmHWM:");
            if s == OK {
                unsafe { f!(mab_ranges_free: fn(H))(h) };
            }
            (s, secs, before, peak)
        }
        "repair_spline" => {
            let take = repair_take(300);
            let j = take.joints;
            let mut r = Vec::with_capacity(REPAIR_FRAMES * j * 4);
            let mut tr = Vec::with_capacity(REPAIR_FRAMES * 3);
            while r.len() < REPAIR_FRAMES * j * 4 {
                let n = ((REPAIR_FRAMES * j * 4 - r.len()) / (j * 4)).min(take.frames);
                r.extend_from_slice(&take.rotations[..n * j * 4]);
                tr.extend_from_slice(&take.translations[..n * 3]);
            }
            let mut m = vec![1u8; REPAIR_FRAMES * j];
            for g in 0..REPAIR_FRAMES / 1000 {
                for f in g * 1000 + 500..g * 1000 + 530 {
                    for k in 18..=20 {
                        m[f * j + k] = 0;
                    }
                }
            }
            caller = 4 * r.len() + 4 * tr.len() + m.len();
            let (before, t0) = reset_peak();
            let mut h: H = null_mut();
            let s = unsafe {
                repair_fn()(
                    null_mut(),
                    take.skel.0,
                    r.as_ptr(),
                    r.len(),
                    tr.as_ptr(),
                    tr.len(),
                    m.as_ptr(),
                    m.len(),
                    REPAIR_FRAMES,
                    null(),
                    0,
                    null(),
                    &mut h,
                    e.p(),
                    e.len(),
                )
            };
            let secs = t0.elapsed().as_secs_f64();
            let peak = vm_kib("VmHWM:");
            if s == OK {
                unsafe { f!(mab_repair_result_free: fn(H))(h) };
            }
            (s, secs, before, peak)
        }
        other => panic!("unknown case {other}"),
    };
    println!(
        "MILLION_RESULT {case} status={status} before_kib={before} peak_kib={peak} caller_kib={} seconds={seconds:.2} message={}",
        caller / 1024,
        e.text().replace('\n', " ")
    );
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
