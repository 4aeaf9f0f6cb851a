//! One process at a time in a run directory. Two processes training the same run (two sweeps
//! with overlapping lists, a `train --resume` beside a sweep) would interleave checkpoints and log
//! lines and leave a run that is neither's. `RunLock` is a file `lock` in the run directory,
//! created exclusively, naming the process (pid, host, start time); it goes when the run is
//! dropped, a panic included. A process killed without unwinding leaves it behind: the next
//! process finds that pid gone (or its start time another's, a reused pid) and takes the lock
//! over, saying so. A lock of another host cannot be checked from here and is refused, with the
//! file to delete named.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

pub const FILE: &str = "lock";

/// Who holds a run directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Holder {
    pub pid: u32,
    pub host: String,
    /// The process's start time in clock ticks since boot (`/proc/<pid>/stat`), where the system
    /// gives it: a pid reused by another process after a reboot or a wrap is then told apart.
    pub start: Option<u64>,
}

impl Holder {
    pub fn current() -> Holder {
        let pid = std::process::id();
        Holder { pid, host: host_name(), start: start_time(pid) }
    }

    /// Whether the process this names still runs: on this host, its pid alive with the same
    /// start time. `None`: another host's, which this one cannot check.
    pub fn alive(&self) -> Option<bool> {
        if self.host != host_name() {
            return None;
        }
        if !pid_exists(self.pid) {
            return Some(false);
        }
        Some(match (self.start, start_time(self.pid)) {
            (Some(a), Some(b)) => a == b,
            _ => true,
        })
    }

    pub fn describe(&self) -> String {
        format!("process {} on {}", self.pid, self.host)
    }
}

/// The holder named by `dir`'s lock file, if there is one (an unreadable one reads as a holder
/// that cannot be checked: refused like another host's).
pub fn holder(dir: &Path) -> Option<Holder> {
    let text = std::fs::read_to_string(dir.join(FILE)).ok()?;
    Some(serde_json::from_str(&text).unwrap_or(Holder {
        pid: 0,
        host: "(an unreadable lock file)".into(),
        start: None,
    }))
}

/// The held lock of one run directory; removed on drop.
#[derive(Debug)]
pub struct RunLock {
    path: PathBuf,
}

impl RunLock {
    /// Take `dir`'s lock (the directory must exist). Refused while a live process holds it, or a
    /// process of another host; a dead holder's lock is taken over.
    pub fn acquire(dir: &Path) -> Result<RunLock> {
        let path = dir.join(FILE);
        let me = Holder::current();
        let body = serde_json::to_vec_pretty(&me)?;
        for _ in 0..2 {
            match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(mut f) => {
                    f.write_all(&body)
                        .and_then(|_| f.sync_all())
                        .with_context(|| format!("cannot write {}", path.display()))?;
                    return Ok(RunLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    // gone between the two calls: its holder has just closed the run; try again
                    let Some(other) = holder(dir) else { continue };
                    match other.alive() {
                        Some(false) => {
                            eprintln!(
                                "{}: the lock of {} was left by a process that has ended: taken over",
                                dir.display(),
                                other.describe()
                            );
                            // another process may take it over at the same moment: one create_new wins
                            let _ = std::fs::remove_file(&path);
                        }
                        Some(true) => bail!(
                            "run directory {} is being trained by {} (its file {}): wait for that process, or stop it \
                             and run this again",
                            dir.display(),
                            other.describe(),
                            path.display()
                        ),
                        None => bail!(
                            "run directory {} is locked by {}, which cannot be checked from {}: if no process trains \
                             it, delete {} and run this again",
                            dir.display(),
                            other.describe(),
                            host_name(),
                            path.display()
                        ),
                    }
                }
                Err(e) => return Err(e).with_context(|| format!("cannot create {}", path.display())),
            }
        }
        bail!("run directory {}: another process took its lock {} at the same moment", dir.display(), path.display())
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // only our own lock: one taken over by a later process (after ours was judged dead) stays
        let ours = std::fs::read_to_string(&self.path)
            .ok()
            .and_then(|t| serde_json::from_str::<Holder>(&t).ok())
            .is_some_and(|h| h == Holder::current());
        if ours {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname writes at most that many bytes
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
    if rc != 0 {
        return "(unknown host)".into();
    }
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

fn pid_exists(pid: u32) -> bool {
    let Ok(p) = libc::pid_t::try_from(pid) else { return false };
    if p <= 0 {
        return false;
    }
    // SAFETY: signal 0 sends nothing; it only asks whether the process exists
    let rc = unsafe { libc::kill(p, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Field 22 of `/proc/<pid>/stat` (after the parenthesised command name, which may hold spaces).
fn start_time(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(19)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("nbagent-lock-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_held_lock_refuses_a_second_holder_and_goes_on_drop() {
        let d = dir("held");
        let lock = RunLock::acquire(&d).unwrap();
        assert_eq!(holder(&d), Some(Holder::current()));
        let e = RunLock::acquire(&d).unwrap_err().to_string();
        assert!(e.contains("is being trained by process") && e.contains(&std::process::id().to_string()), "{e}");
        drop(lock);
        assert!(!d.join(FILE).exists());
        drop(RunLock::acquire(&d).unwrap());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_dead_holders_lock_is_taken_over_and_another_hosts_refused() {
        let d = dir("stale");
        // a pid above every system's pid_max: no process has it
        let pid = i32::MAX as u32;
        assert!(!pid_exists(pid));
        let dead = Holder { pid, host: host_name(), start: None };
        std::fs::write(d.join(FILE), serde_json::to_vec(&dead).unwrap()).unwrap();
        assert_eq!(dead.alive(), Some(false));
        let lock = RunLock::acquire(&d).unwrap();
        assert_eq!(holder(&d), Some(Holder::current()));
        drop(lock);
        // a reused pid: alive, but with another start time
        let me = Holder::current();
        if let Some(s) = me.start {
            assert_eq!(Holder { start: Some(s + 1), ..me.clone() }.alive(), Some(false));
        }
        let far = Holder { pid: 1, host: "another-host.example".into(), start: None };
        std::fs::write(d.join(FILE), serde_json::to_vec(&far).unwrap()).unwrap();
        let e = RunLock::acquire(&d).unwrap_err().to_string();
        assert!(e.contains("cannot be checked") && e.contains("delete"), "{e}");
        assert!(d.join(FILE).exists(), "another host's lock stays");
        std::fs::write(d.join(FILE), b"not json").unwrap();
        assert!(RunLock::acquire(&d).unwrap_err().to_string().contains("unreadable"));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
