//! Per-call latency of every kernel case, recorded in HdrHistograms: p50, p99, p99.9 and max,
//! and each kernel's p50 against its floor's p50 measured in the same run.
//!
//! `cargo run --release -p vigil-perf --bin kernel_latency [-- --calls N] [--json]`

use std::time::Instant;

use hdrhistogram::Histogram;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let calls: u64 = args
        .iter()
        .position(|a| a == "--calls")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000);
    let json = args.iter().any(|a| a == "--json");
    let mut rows = Vec::new();
    for mut case in vigil_perf::cases() {
        let mut h = match Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3) {
            Ok(h) => h,
            Err(e) => {
                eprintln!("cannot create a histogram: {e}");
                std::process::exit(1);
            }
        };
        for _ in 0..calls / 10 {
            (case.run)();
        }
        for _ in 0..calls {
            let t = Instant::now();
            (case.run)();
            h.saturating_record(t.elapsed().as_nanos() as u64);
        }
        rows.push((case.name, case.floor, case.bytes, h));
    }
    let p50 = |name: &str| {
        rows.iter()
            .find(|r| r.0 == name)
            .map(|r| r.3.value_at_quantile(0.5))
    };
    let mut out = Vec::new();
    if !json {
        println!(
            "{:<28} {:>9} {:>9} {:>9} {:>9} {:>8} {:>10}  floor",
            "case", "p50 µs", "p99 µs", "p99.9 µs", "max µs", "GB/s", "×floor p50"
        );
    }
    for (name, floor, bytes, h) in &rows {
        let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
        let ratio = floor
            .and_then(&p50)
            .map(|f| h.value_at_quantile(0.5) as f64 / f as f64);
        let gbs = *bytes as f64 / h.value_at_quantile(0.5).max(1) as f64;
        if json {
            out.push(serde_json::json!({
                "case": name, "floor": floor, "calls": calls, "p50_us": us(0.5), "p99_us": us(0.99),
                "p999_us": us(0.999), "max_us": h.max() as f64 / 1e3, "gb_per_s": gbs, "ratio_to_floor_p50": ratio,
            }));
        } else {
            println!(
                "{name:<28} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {gbs:>8.2} {:>10}  {}",
                us(0.5),
                us(0.99),
                us(0.999),
                h.max() as f64 / 1e3,
                ratio.map_or("-".to_string(), |r| format!("{r:.2}")),
                floor.unwrap_or("")
            );
        }
    }
    if json {
        println!("{}", serde_json::Value::Array(out));
    }
}
