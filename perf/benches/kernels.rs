//! criterion benchmarks of the kernel cases in `vigil_perf::cases()`, each beside its floor;
//! after the run, the ratio of each kernel's median to its floor's median is printed.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use criterion::Criterion;

fn main() {
    let mut c = Criterion::default()
        .configure_from_args()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    let mut medians: BTreeMap<&'static str, f64> = BTreeMap::new();
    let mut floors = Vec::new();
    for mut case in vigil_perf::cases() {
        let mut per_iter = Vec::new();
        c.bench_function(case.name, |b| {
            b.iter_custom(|iters| {
                let t = Instant::now();
                for _ in 0..iters {
                    (case.run)();
                }
                let e = t.elapsed();
                per_iter.push(e.as_secs_f64() / iters as f64);
                e
            })
        });
        per_iter.sort_by(f64::total_cmp);
        if let Some(m) = per_iter.get(per_iter.len() / 2) {
            medians.insert(case.name, *m);
        }
        if let Some(f) = case.floor {
            floors.push((case.name, f));
        }
    }
    c.final_summary();
    println!(
        "\n{:<28} {:>12} {:<26} {:>12} {:>8}",
        "kernel", "median", "floor", "median", "ratio"
    );
    for (k, f) in floors {
        if let (Some(a), Some(b)) = (medians.get(k), medians.get(f)) {
            println!(
                "{k:<28} {:>10.2}µs {f:<26} {:>10.2}µs {:>8.2}",
                a * 1e6,
                b * 1e6,
                a / b
            );
        }
    }
}
