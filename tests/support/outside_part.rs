// Shared by the tests that need a part from outside the repository (all-MiniLM-L6-v2, a Redis
// server, nginx): each `include!`s this file. When the part is missing, a test calls
// `outside_part_missing`: under CI (`CI` set, as `.ci/run` runs) that FAILS the test, so CI can
// never lose one silently; elsewhere the test is skipped with a `SKIPPED` line written straight
// to the terminal (the harness captures `eprintln!`, not this), next to its `... ok` line.
// Tests whose crate has a build script also show as `ignored` with the reason (server/build.rs).

/// True when the environment says this is CI: `CI` is set and is not empty, `0` or `false`.
#[allow(dead_code)]
fn running_in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| {
        let v = v.trim();
        !(v.is_empty() || v == "0" || v.eq_ignore_ascii_case("false"))
    })
}

/// Fails the test under CI, or prints why it is skipped: `test` needs `part`, `how` says how
/// to provide it.
#[allow(dead_code)]
fn outside_part_missing(test: &str, part: &str, how: &str) {
    if running_in_ci() {
        panic!("{test}: CI is set, so {part} must be present, and it is not: {how}");
    }
    use std::io::Write;
    let _ =
        std::io::stderr().write_all(format!("SKIPPED {test}: needs {part}; {how}\n").as_bytes());
}
