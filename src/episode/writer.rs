//! The process a durable recording names as its writer (root attrs `writer_host`, `writer_pid`,
//! `writer_boot_id`, `writer_start`; FORMAT.md): whether it still runs, as far as this machine
//! can tell. On its own machine by `/proc`: the pid is there, the boot is the same, and the
//! process started when the writer did (a pid reused by another process has another start
//! time). Elsewhere, not known.

use super::{MetaValue, Writer, WriterState};

/// The writer a file's root attrs name, and whether it runs. `None` where they name none.
pub fn from_attrs(attrs: &[(String, MetaValue)]) -> Option<Writer> {
    let get = |k: &str| attrs.iter().find(|(n, _)| n == k).map(|(_, v)| v);
    let host = match get("writer_host")? {
        MetaValue::Str(s) => s.clone(),
        _ => return None,
    };
    let pid = match get("writer_pid")? {
        MetaValue::Int(p) => *p,
        _ => return None,
    };
    let boot = match get("writer_boot_id") {
        Some(MetaValue::Str(s)) => Some(s.as_str()),
        _ => None,
    };
    let start = match get("writer_start") {
        Some(MetaValue::Int(s)) => Some(*s),
        _ => None,
    };
    let state = state(&host, pid, boot, start);
    Some(Writer { host, pid, state })
}

/// Whether process `pid` of `host` runs, on this machine.
pub fn state(host: &str, pid: i64, boot: Option<&str>, start: Option<i64>) -> WriterState {
    if host_name().as_deref() != Some(host) {
        return WriterState::Elsewhere;
    }
    if let (Some(b), Some(now)) = (boot, read_trimmed("/proc/sys/kernel/random/boot_id")) {
        if b != now {
            return WriterState::Gone; // rebooted since: every process of then is gone
        }
    }
    if pid <= 0 {
        return WriterState::Gone;
    }
    let Some(stat) = read_trimmed(&format!("/proc/{pid}/stat")) else {
        return WriterState::Gone;
    };
    match (start, start_time(&stat)) {
        (Some(want), Some(got)) if want != got => WriterState::Gone, // another process now
        _ if is_zombie(&stat) => WriterState::Gone,
        _ => WriterState::Running,
    }
}

/// This machine's name, as the writer's `socket.gethostname()` gives it.
pub fn host_name() -> Option<String> {
    read_trimmed("/proc/sys/kernel/hostname").or_else(|| std::env::var("HOSTNAME").ok())
}

fn read_trimmed(path: &str) -> Option<String> {
    std::fs::read_to_string(path)
        .ok()
        .map(|s| s.trim().to_string())
}

/// Field 22 of `/proc/<pid>/stat` (the start time, clock ticks since boot); the fields after
/// the parenthesised command name start at 3.
fn start_time(stat: &str) -> Option<i64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(19)?.parse().ok()
}

/// A process that has exited and not yet been reaped (state `Z`): it writes nothing more.
fn is_zombie(stat: &str) -> bool {
    stat.rfind(')')
        .and_then(|i| stat[i + 1..].split_whitespace().next())
        .is_some_and(|s| s == "Z" || s == "X")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_runs_and_a_reused_pid_or_another_host_does_not() {
        let me = std::process::id() as i64;
        let host = host_name().expect("a host name");
        let stat = std::fs::read_to_string(format!("/proc/{me}/stat")).unwrap();
        let start = start_time(&stat).expect("a start time");
        let boot = read_trimmed("/proc/sys/kernel/random/boot_id");
        assert_eq!(
            state(&host, me, boot.as_deref(), Some(start)),
            WriterState::Running
        );
        assert_eq!(
            state(&host, me, boot.as_deref(), Some(start + 1)),
            WriterState::Gone
        );
        assert_eq!(
            state(&host, me, Some("another boot"), None),
            WriterState::Gone
        );
        assert_eq!(
            state("some-other-machine.example", me, None, None),
            WriterState::Elsewhere
        );
        // A pid beyond the kernel's limit is no process.
        assert_eq!(state(&host, 1 << 30, None, None), WriterState::Gone);
    }

    #[test]
    fn the_start_time_is_read_past_a_command_name_with_spaces_and_parentheses() {
        let stat = "123 (a (b) c) S 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16 17 18 4242 19 20";
        assert_eq!(start_time(stat), Some(4242));
        assert!(!is_zombie(stat));
        assert!(is_zombie("9 (x) Z 1 2"));
    }
}
