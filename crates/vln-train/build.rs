//! Records the git revision the trainer was built from, so a checkpoint's metadata names the
//! code that trained it (not whatever the source tree holds when the checkpoint is written).

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let revision = git(&["rev-parse", "--short=12", "HEAD"]).unwrap_or_else(|| "unknown".into());
    // Uncommitted changes to tracked files make it another program than the revision.
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    let suffix = if dirty { "-modified" } else { "" };
    println!("cargo:rustc-env=VLN_TRAIN_BUILD_REVISION={revision}{suffix}");
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        // A commit moves HEAD or the branch it points to.
        println!("cargo:rerun-if-changed={dir}/HEAD");
        println!("cargo:rerun-if-changed={dir}/refs/heads");
        println!("cargo:rerun-if-changed={dir}/packed-refs");
        println!("cargo:rerun-if-changed={dir}/index");
    }
    // An edit to the code that trains reruns this, so that `-modified` stays true.
    for dir in ["src", "../vln-model/src", "../vln-env/src"] {
        println!("cargo:rerun-if-changed={dir}");
    }
    println!("cargo:rerun-if-changed=build.rs");
}
