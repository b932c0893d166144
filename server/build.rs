//! Build-time check for the tests that need a Redis server (`tests/failover.rs`): they are
//! `#[ignore]`d with their reason unless `VLN_TEST_REDIS_URL` is set, so a local
//! `cargo test` shows them as ignored instead of passing vacuously. Under CI (`CI` set) they
//! are never ignored, and fail when Redis is missing.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(vln_test_redis)");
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
}
