//! Process CPU time and medians for the timing programs (the mab-model benches, and
//! mab-motion's fill_speed example by `#[path]`). On a shared machine wall time swings with
//! the other load; CPU time much less.

/// CPU seconds (user + system, all threads) this process has used, from /proc/self/stat in
/// 10 ms ticks (Linux; 0 elsewhere).
pub fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // The fields after the command name, which is in parentheses and may hold spaces.
    let Some(rest) = stat.rsplit(')').next() else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // utime and stime, fields 14 and 15 of the line, are 12 and 13 after the name.
    (ticks(11) + ticks(12)) / 100.0
}

/// CPU nanoseconds of all this process's threads, from /proc/self/task/*/schedstat (Linux; 0
/// elsewhere): finer than the ticks of `cpu_seconds`, fine enough to time one call.
pub fn cpu_nanos() -> u64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else {
        return 0;
    };
    dir.flatten()
        .filter_map(|e| std::fs::read_to_string(e.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum()
}

/// The median of `v` (the upper one of an even count); `v` must not be empty.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}
