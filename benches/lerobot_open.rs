//! attnscope's side of benches/lerobot_dataset.py, through the library as the app and the
//! commands use it: prints one JSON object of timings (seconds) for a LeRobot dataset.
//!
//!     cargo bench --bench lerobot_open -- ROOT [EPISODE...]
//!
//! - `list`: the catalog of the dataset root (what the browser and `info DIR` list: every
//!   episode with task, length, success), from nothing;
//! - per episode asked for: `first` (open it by address, read every series and the first frame
//!   of each camera: the inspector's first screen), then `step` (every step's frames of every
//!   camera in order after the first: what the app's frame worker decodes as the cursor moves);
//! - `summary`: `summary ROOT`'s rows (analysis::summarise over every episode).
//!
//! Without a ROOT (as `cargo test --all-targets` runs it) it does nothing.

use std::time::Instant;

use attnscope::analysis::{summarise, Cache};
use attnscope::episode::{self, catalog};
use attnscope::relevancy::Params;

/// The process's CPU time so far (every thread), seconds.
fn cpu() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let Some(root) = args.first() else {
        eprintln!("lerobot_open: no dataset given (benches/lerobot_dataset.py runs it)");
        return;
    };
    let t = Instant::now();
    let entries = catalog::expand(std::slice::from_ref(root));
    let list = t.elapsed().as_secs_f64();
    let eps: Vec<episode::Episode> = entries
        .into_iter()
        .flat_map(|e| e.result.unwrap_or_else(|err| panic!("{err}")))
        .collect();
    let listed = eps.len();
    let rows_with_task = eps.iter().filter(|e| e.task_name().is_some()).count();
    let mut per = Vec::new();
    for which in &args[1..] {
        let address = format!("{root}#episode_{which}");
        let t = Instant::now();
        let c0 = cpu();
        let ep = episode::open_one(&address).unwrap_or_else(|e| panic!("{e}"));
        let open = t.elapsed().as_secs_f64();
        for s in &ep.series {
            ep.read_series(&s.name).unwrap_or_else(|e| panic!("{e}"));
        }
        let series = t.elapsed().as_secs_f64() - open;
        for c in &ep.cameras {
            ep.read_frame(&c.name, 0).unwrap_or_else(|e| panic!("{e}"));
        }
        let first = t.elapsed().as_secs_f64();
        let first_cpu = cpu() - c0;
        let t = Instant::now();
        let c0 = cpu();
        for step in 1..ep.steps {
            for c in &ep.cameras {
                ep.read_frame(&c.name, step)
                    .unwrap_or_else(|e| panic!("{e}"));
            }
        }
        let step = t.elapsed().as_secs_f64();
        let step_cpu = cpu() - c0;
        per.push(serde_json::json!({
            "episode": which, "steps": ep.steps, "cameras": ep.cameras.len(),
            "first": first, "first_open": open, "first_series": series,
            "first_frames": first - open - series, "step_total": step,
            "steps_per_s": (ep.steps - 1) as f64 / step,
            "first_cpu": first_cpu, "step_cpu": step_cpu,
            "steps_per_cpu_s": (ep.steps - 1) as f64 / step_cpu,
        }));
    }
    let t = Instant::now();
    let cache = Cache::new();
    let params = Params::default();
    let rows: Vec<_> = eps
        .iter()
        .map(|e| summarise(e, &cache, &params).unwrap_or_else(|err| panic!("{err}")))
        .collect();
    let summary = t.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "list": list, "listed": listed, "with_task": rows_with_task,
            "episodes": per, "summary": summary, "summary_rows": rows.len(),
        })
    );
}
