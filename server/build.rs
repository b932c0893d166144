//! Build-time checks for the tests that need an outside part: a Redis server
//! (`tests/failover.rs`, `tests/nginx.rs`: `VLN_TEST_REDIS_URL` set) and nginx
//! (`tests/nginx.rs`: an `nginx` on PATH or in /usr/sbin). Without them the tests are
//! `#[ignore]`d with their reason, so a local `cargo test` shows them as ignored instead of
//! passing vacuously. Under CI (`CI` set) they are never ignored, and fail when a part is
//! missing.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(vln_test_redis)");
    println!("cargo::rustc-check-cfg=cfg(vln_test_nginx)");
    println!("cargo:rerun-if-env-changed=PATH");
    println!("cargo:rerun-if-env-changed=VLN_TEST_REDIS_URL");
    println!("cargo:rerun-if-env-changed=CI");
    let set = |name: &str| {
        std::env::var(name).is_ok_and(|v| {
            let v = v.trim();
            !(v.is_empty() || v == "0" || v.eq_ignore_ascii_case("false"))
        })
    };
    if set("VLN_TEST_REDIS_URL") || set("CI") {
        println!("cargo:rustc-cfg=vln_test_redis");
    }
    let on_path = std::env::var_os("PATH").is_some_and(|path| {
        std::env::split_paths(&path)
            .chain([std::path::PathBuf::from("/usr/sbin")])
            .any(|dir| dir.join("nginx").is_file())
    });
    if on_path || set("CI") {
        println!("cargo:rustc-cfg=vln_test_nginx");
    }
}
