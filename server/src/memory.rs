//! The session memory budget (`--max-session-memory`): how it is written (`512MiB`, `4GiB`,
//! plain bytes, or a share of the memory this process may use, `50%`), and how much memory the
//! process may use: the tightest cgroup limit on it (v2 `memory.max`, v1
//! `memory.limit_in_bytes`, on its own cgroup and every ancestor), else the machine's
//! `MemTotal`.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use bytesize::ByteSize;

/// The default budget, as a share of the memory the process may use: the other half is left to
/// the model's weights (and their packed copies), the language passes and batches in flight,
/// the observations of steps in flight and the allocator's slack.
pub const DEFAULT_SHARE_PERCENT: f64 = 50.0;

/// `--max-session-memory` as written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MemoryBudget {
    /// An absolute number of bytes.
    Bytes(u64),
    /// A share, in percent (0, 100], of the memory the process may use.
    Percent(f64),
}

impl Default for MemoryBudget {
    fn default() -> Self {
        Self::Percent(DEFAULT_SHARE_PERCENT)
    }
}

impl fmt::Display for MemoryBudget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Bytes(b) => write!(f, "{}", ByteSize(*b).display().iec()),
            Self::Percent(p) => write!(f, "{p}%"),
        }
    }
}

impl FromStr for MemoryBudget {
    type Err = String;

    /// `512MiB`, `4GiB`, `4 GiB`, `1.5GiB` (binary units), `4GB` (10^9), `1048576` (bytes), or
    /// `50%` of the memory the process may use.
    fn from_str(s: &str) -> Result<Self, String> {
        let v = s.trim();
        if let Some(p) = v.strip_suffix('%') {
            let p: f64 = p
                .trim()
                .parse()
                .map_err(|_| format!("expected a percentage such as `50%`, got {s:?}"))?;
            if !(p > 0.0 && p <= 100.0) {
                return Err(format!(
                    "expected a share above 0% and at most 100% of the memory the process may \
                     use, got {s:?}"
                ));
            }
            return Ok(Self::Percent(p));
        }
        let bytes: ByteSize = v.parse().map_err(|e| {
            format!(
                "expected a size such as `512MiB`, `4GiB`, `4GB` (10^9 bytes) or a number of \
                 bytes, or a share such as `50%`, got {s:?} ({e})"
            )
        })?;
        if bytes.as_u64() == 0 {
            return Err(format!("expected at least 1 byte, got {s:?}"));
        }
        Ok(Self::Bytes(bytes.as_u64()))
    }
}

/// Where the memory the process may use was read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LimitSource {
    /// A cgroup v2 `memory.max` (the file).
    CgroupV2(PathBuf),
    /// A cgroup v1 `memory.limit_in_bytes` (the file).
    CgroupV1(PathBuf),
    /// The machine's total memory (`/proc/meminfo` `MemTotal`): no cgroup limit applies.
    MemTotal,
    /// Nothing could be read (not Linux, or /proc is missing).
    Unknown,
}

impl fmt::Display for LimitSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::CgroupV2(p) | Self::CgroupV1(p) => write!(f, "{}", p.display()),
            Self::MemTotal => f.write_str("/proc/meminfo MemTotal"),
            Self::Unknown => f.write_str("unknown (no cgroup limit or /proc/meminfo found)"),
        }
    }
}

/// The memory this process may use.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MemoryLimit {
    /// Bytes (`None` when nothing could be read).
    pub bytes: Option<u64>,
    /// Where it was read.
    pub source: LimitSource,
}

impl MemoryLimit {
    /// Reads the limit of this process from `/proc` and `/sys`.
    pub fn detect() -> Self {
        Self::detect_under(Path::new("/"))
    }

    /// Like [`MemoryLimit::detect`], with `/proc` and the cgroup mounts under `root` (tests).
    pub fn detect_under(root: &Path) -> Self {
        let total = read(&root.join("proc/meminfo")).and_then(|s| mem_total(&s));
        let cgroups = read(&root.join("proc/self/cgroup")).unwrap_or_default();
        let mounts = read(&root.join("proc/self/mountinfo")).unwrap_or_default();
        let mut best: Option<(u64, LimitSource)> = None;
        let mut consider = |bytes: u64, source: LimitSource| {
            // cgroup v1 writes "unlimited" as a huge number; a limit above the machine's
            // memory does not bind either.
            if total.is_some_and(|t| bytes >= t) || bytes >= 1 << 62 {
                return;
            }
            if best.as_ref().is_none_or(|(b, _)| bytes < *b) {
                best = Some((bytes, source));
            }
        };
        for (version, dir) in cgroup_dirs(root, &cgroups, &mounts) {
            let file = dir.join(match version {
                2 => "memory.max",
                _ => "memory.limit_in_bytes",
            });
            let Some(text) = read(&file) else { continue };
            let Ok(bytes) = text.trim().parse::<u64>() else {
                continue; // "max": no limit at this level
            };
            let shown = Path::new("/").join(file.strip_prefix(root).unwrap_or(&file));
            consider(
                bytes,
                if version == 2 {
                    LimitSource::CgroupV2(shown)
                } else {
                    LimitSource::CgroupV1(shown)
                },
            );
        }
        match (best, total) {
            (Some((bytes, source)), _) => Self {
                bytes: Some(bytes),
                source,
            },
            (None, Some(t)) => Self {
                bytes: Some(t),
                source: LimitSource::MemTotal,
            },
            (None, None) => Self {
                bytes: None,
                source: LimitSource::Unknown,
            },
        }
    }
}

impl MemoryBudget {
    /// The budget in bytes against `limit`. A share of an unknown limit is an error (name a
    /// size instead).
    pub fn resolve(&self, limit: &MemoryLimit) -> Result<u64, String> {
        match *self {
            Self::Bytes(b) => Ok(b),
            Self::Percent(p) => match limit.bytes {
                Some(l) => Ok(((l as f64) * p / 100.0).max(1.0) as u64),
                None => Err(format!(
                    "{p}% of the memory the process may use, but that is unknown (no cgroup \
                     limit and no /proc/meminfo); give a size such as `4GiB`"
                )),
            },
        }
    }
}

fn read(path: &Path) -> Option<String> {
    std::fs::read_to_string(path).ok()
}

fn mem_total(meminfo: &str) -> Option<u64> {
    let line = meminfo.lines().find(|l| l.starts_with("MemTotal:"))?;
    let mut parts = line["MemTotal:".len()..].split_whitespace();
    let value: u64 = parts.next()?.parse().ok()?;
    let factor = match parts.next() {
        Some("kB") | Some("KB") | Some("kb") => 1024,
        None => 1,
        Some(_) => return None,
    };
    Some(value * factor)
}

/// The cgroup directories whose memory limits bind this process, each with its cgroup
/// version: its own cgroup and every ancestor up to the mount point, for the v2 hierarchy and
/// for the v1 memory controller.
fn cgroup_dirs(root: &Path, cgroups: &str, mounts: &str) -> Vec<(u8, PathBuf)> {
    // (version, mount root within the hierarchy, mount point)
    let mut v2_mount: Option<(String, PathBuf)> = None;
    let mut v1_mount: Option<(String, PathBuf)> = None;
    for line in mounts.lines() {
        // id parent major:minor root mountpoint options [optional...] - fstype source superopts
        let Some((left, right)) = line.split_once(" - ") else {
            continue;
        };
        let left: Vec<&str> = left.split(' ').collect();
        let right: Vec<&str> = right.split(' ').collect();
        if left.len() < 5 || right.is_empty() {
            continue;
        }
        let (mount_root, point) = (left[3].to_string(), PathBuf::from(left[4]));
        match right[0] {
            "cgroup2" if v2_mount.is_none() => v2_mount = Some((mount_root, point)),
            "cgroup"
                if v1_mount.is_none()
                    && right
                        .get(2)
                        .is_some_and(|o| o.split(',').any(|x| x == "memory")) =>
            {
                v1_mount = Some((mount_root, point))
            }
            _ => {}
        }
    }
    // Without mountinfo, assume the usual mount points.
    if mounts.trim().is_empty() {
        v2_mount = Some(("/".into(), PathBuf::from("/sys/fs/cgroup")));
        v1_mount = Some(("/".into(), PathBuf::from("/sys/fs/cgroup/memory")));
    }
    let mut out = Vec::new();
    for line in cgroups.lines() {
        // hierarchy-id:controllers:path
        let mut parts = line.splitn(3, ':');
        let (Some(id), Some(controllers), Some(path)) = (parts.next(), parts.next(), parts.next())
        else {
            continue;
        };
        let (version, mount) = if id == "0" && controllers.is_empty() {
            (2u8, &v2_mount)
        } else if controllers.split(',').any(|c| c == "memory") {
            (1u8, &v1_mount)
        } else {
            continue;
        };
        let Some((mount_root, point)) = mount else {
            continue;
        };
        let base = root.join(point.strip_prefix("/").unwrap_or(point));
        // Inside a cgroup namespace the path is relative to the mount's root.
        let rel = Path::new(path)
            .strip_prefix(mount_root.as_str())
            .unwrap_or(Path::new(path));
        let rel = rel.strip_prefix("/").unwrap_or(rel);
        let mut dir = base.join(rel);
        loop {
            out.push((version, dir.clone()));
            if dir == base || !dir.pop() || !dir.starts_with(&base) {
                break;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_shares_parse_and_bad_values_say_what_was_expected() {
        assert_eq!(
            "512MiB".parse::<MemoryBudget>().unwrap(),
            MemoryBudget::Bytes(512 << 20)
        );
        assert_eq!(
            "4GiB".parse::<MemoryBudget>().unwrap(),
            MemoryBudget::Bytes(4 << 30)
        );
        assert_eq!(
            "4 GiB".parse::<MemoryBudget>().unwrap(),
            MemoryBudget::Bytes(4 << 30)
        );
        assert_eq!(
            "4GB".parse::<MemoryBudget>().unwrap(),
            MemoryBudget::Bytes(4_000_000_000)
        );
        assert_eq!(
            "1048576".parse::<MemoryBudget>().unwrap(),
            MemoryBudget::Bytes(1 << 20)
        );
        assert_eq!(
            "1.5GiB".parse::<MemoryBudget>().unwrap(),
            MemoryBudget::Bytes(3 << 29)
        );
        assert_eq!(
            "25%".parse::<MemoryBudget>().unwrap(),
            MemoryBudget::Percent(25.0)
        );
        for bad in [
            "", "lots", "4GiBs", "-1GiB", "0", "0MiB", "0%", "101%", "x%",
        ] {
            let e = bad.parse::<MemoryBudget>().unwrap_err();
            assert!(e.contains("expected"), "{bad:?}: {e}");
            assert!(e.contains(&format!("{bad:?}")), "{bad:?}: {e}");
        }
    }

    #[test]
    fn a_share_resolves_against_the_limit() {
        let limit = MemoryLimit {
            bytes: Some(8 << 30),
            source: LimitSource::MemTotal,
        };
        assert_eq!(MemoryBudget::Percent(50.0).resolve(&limit), Ok(4 << 30));
        assert_eq!(MemoryBudget::Bytes(123).resolve(&limit), Ok(123));
        let unknown = MemoryLimit {
            bytes: None,
            source: LimitSource::Unknown,
        };
        assert!(MemoryBudget::Percent(50.0)
            .resolve(&unknown)
            .unwrap_err()
            .contains("4GiB"));
    }

    /// A fake root with /proc/meminfo, /proc/self/{cgroup,mountinfo} and cgroup files.
    struct FakeRoot(PathBuf);

    impl FakeRoot {
        fn new(name: &str) -> Self {
            let dir = std::env::temp_dir().join(format!(
                "vln-memory-{name}-{}-{:x}",
                std::process::id(),
                rand::random::<u64>()
            ));
            std::fs::create_dir_all(&dir).unwrap();
            Self(dir)
        }
        fn write(&self, path: &str, text: &str) -> &Self {
            let p = self.0.join(path);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, text).unwrap();
            self
        }
    }

    impl Drop for FakeRoot {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    const MEMINFO: &str = "MemTotal:       24683536 kB\nMemFree:        1000 kB\n";
    const TOTAL: u64 = 24683536 * 1024;

    #[test]
    fn no_cgroup_limit_falls_back_to_mem_total() {
        let r = FakeRoot::new("total");
        r.write("proc/meminfo", MEMINFO);
        let limit = MemoryLimit::detect_under(&r.0);
        assert_eq!(limit.bytes, Some(TOTAL));
        assert_eq!(limit.source, LimitSource::MemTotal);
    }

    #[test]
    fn cgroup_v2_limit_of_the_process_or_an_ancestor_binds() {
        let r = FakeRoot::new("v2");
        r.write("proc/meminfo", MEMINFO)
            .write("proc/self/cgroup", "0::/kubepods/pod1/ctr\n")
            .write(
                "proc/self/mountinfo",
                "30 23 0:26 / /sys/fs/cgroup rw,nosuid - cgroup2 cgroup2 rw,nsdelegate\n",
            )
            .write("sys/fs/cgroup/kubepods/pod1/ctr/memory.max", "max\n")
            .write("sys/fs/cgroup/kubepods/pod1/memory.max", "2147483648\n")
            .write("sys/fs/cgroup/kubepods/memory.max", "8589934592\n");
        let limit = MemoryLimit::detect_under(&r.0);
        assert_eq!(limit.bytes, Some(2 << 30));
        assert_eq!(
            limit.source,
            LimitSource::CgroupV2(PathBuf::from("/sys/fs/cgroup/kubepods/pod1/memory.max"))
        );
        // Inside a cgroup namespace: "0::/" and the limit on the mount's root.
        let r = FakeRoot::new("v2ns");
        r.write("proc/meminfo", MEMINFO)
            .write("proc/self/cgroup", "0::/\n")
            .write(
                "proc/self/mountinfo",
                "30 23 0:26 / /sys/fs/cgroup rw - cgroup2 cgroup2 rw\n",
            )
            .write("sys/fs/cgroup/memory.max", "1073741824\n");
        assert_eq!(MemoryLimit::detect_under(&r.0).bytes, Some(1 << 30));
    }

    #[test]
    fn cgroup_v1_limit_binds_and_its_unlimited_value_does_not() {
        let r = FakeRoot::new("v1");
        r.write("proc/meminfo", MEMINFO)
            .write(
                "proc/self/cgroup",
                "4:memory:/process_api/abc\n3:cpuset:/\n0::/\n",
            )
            .write(
                "proc/self/mountinfo",
                "36 32 0:33 / /sys/fs/cgroup/memory rw,relatime - cgroup cgroup rw,memory\n\
                 42 32 0:39 / /sys/fs/cgroup/unified rw,relatime - cgroup2 cgroup2 rw\n",
            )
            .write(
                "sys/fs/cgroup/memory/process_api/abc/memory.limit_in_bytes",
                "9223372036854771712\n",
            )
            .write(
                "sys/fs/cgroup/memory/process_api/memory.limit_in_bytes",
                "4294967296\n",
            )
            .write(
                "sys/fs/cgroup/memory/memory.limit_in_bytes",
                "9223372036854771712\n",
            );
        let limit = MemoryLimit::detect_under(&r.0);
        assert_eq!(limit.bytes, Some(4 << 30));
        assert_eq!(
            limit.source,
            LimitSource::CgroupV1(PathBuf::from(
                "/sys/fs/cgroup/memory/process_api/memory.limit_in_bytes"
            ))
        );
        // A limit above the machine's memory does not bind.
        r.write(
            "sys/fs/cgroup/memory/process_api/memory.limit_in_bytes",
            &format!("{}\n", TOTAL * 2),
        );
        assert_eq!(
            MemoryLimit::detect_under(&r.0).source,
            LimitSource::MemTotal
        );
    }

    #[test]
    fn nothing_readable_is_unknown() {
        let r = FakeRoot::new("none");
        let limit = MemoryLimit::detect_under(&r.0);
        assert_eq!(limit.bytes, None);
        assert_eq!(limit.source, LimitSource::Unknown);
    }
}
