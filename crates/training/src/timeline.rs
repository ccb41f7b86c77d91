//! A training step's timeline, when asked for: what the step's thread did and when (forward,
//! backward, packing, each bucket's read back, clipping, the optimizer, waits on data and on the
//! device) and, on a second lane, each bucket's all-reduce from hand-off to its sum. Written as
//! Chrome-trace JSON, which Perfetto and chrome://tracing open.
//!
//! On a GPU the forward and backward spans measure queueing the work, not running it: the
//! device runs it behind the host, and the time shows where the host next waits for it, a read
//! back (a span named `read back ...`).

use std::borrow::Cow;
use std::cell::RefCell;
use std::time::Instant;

use serde::Serialize;

/// Where a span ran.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Lane {
    /// The step's own thread.
    Step,
    /// The collective's threads, summing a bucket with the peers'.
    Collective,
}

/// One span, in microseconds since the timeline started.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Span {
    pub name: Cow<'static, str>,
    pub lane: Lane,
    pub start_us: f64,
    pub duration_us: f64,
}

/// The spans of the steps while it is on; recording nothing while off.
/// Shared by reference through a step, hence the cell.
pub struct Timeline {
    origin: Instant,
    spans: Option<RefCell<Vec<Span>>>,
}

impl Timeline {
    pub fn off() -> Self {
        Timeline { origin: Instant::now(), spans: None }
    }

    /// Recording, with times counted from now.
    pub fn on() -> Self {
        Timeline { origin: Instant::now(), spans: Some(RefCell::new(Vec::new())) }
    }

    pub fn is_on(&self) -> bool {
        self.spans.is_some()
    }

    /// Records a span on `lane` from `started` to now.
    pub fn span(&self, name: impl Into<Cow<'static, str>>, lane: Lane, started: Instant) {
        if let Some(spans) = &self.spans {
            let start_us = started.saturating_duration_since(self.origin).as_secs_f64() * 1e6;
            let duration_us = started.elapsed().as_secs_f64() * 1e6;
            spans.borrow_mut().push(Span { name: name.into(), lane, start_us, duration_us });
        }
    }

    /// The spans recorded since the last call.
    pub fn take(&self) -> Vec<Span> {
        self.spans.as_ref().map(|s| std::mem::take(&mut *s.borrow_mut())).unwrap_or_default()
    }
}

/// The steps of one traced process (a rank of a run, a batch size of a bench), under its name.
pub struct Traced {
    pub name: String,
    /// Each step's number and spans.
    pub steps: Vec<(u64, Vec<Span>)>,
}

/// The Chrome-trace document of `processes`: one trace process each, one thread per lane,
/// complete events ("ph": "X") in microseconds, the step of each span in its arguments.
pub fn chrome_trace(processes: &[Traced]) -> serde_json::Value {
    let mut events = Vec::new();
    for (pid, process) in processes.iter().enumerate() {
        events.push(serde_json::json!({"name": "process_name", "ph": "M", "pid": pid, "args": {"name": process.name}}));
        for (tid, lane) in ["step", "collective"].into_iter().enumerate() {
            events.push(
                serde_json::json!({"name": "thread_name", "ph": "M", "pid": pid, "tid": tid, "args": {"name": lane}}),
            );
        }
        for (step, spans) in &process.steps {
            events.extend(spans.iter().map(|s| {
                serde_json::json!({
                    "name": s.name,
                    "cat": "train",
                    "ph": "X",
                    "ts": s.start_us,
                    "dur": s.duration_us,
                    "pid": pid,
                    "tid": match s.lane { Lane::Step => 0, Lane::Collective => 1 },
                    "args": {"step": step},
                })
            }));
        }
    }
    serde_json::json!({"traceEvents": events, "displayTimeUnit": "ms"})
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_are_recorded_only_while_on_and_become_complete_events() {
        let off = Timeline::off();
        off.span("forward", Lane::Step, Instant::now());
        assert!(off.take().is_empty());

        let on = Timeline::on();
        let started = Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(2));
        on.span("forward", Lane::Step, started);
        on.span(format!("bucket {}", 0), Lane::Collective, Instant::now());
        let spans = on.take();
        assert_eq!(spans.len(), 2);
        assert!(spans[0].duration_us >= 2000.0);
        assert!(on.take().is_empty(), "taken once");

        let trace = chrome_trace(&[
            Traced { name: "rank 0".into(), steps: Vec::new() },
            Traced { name: "rank 1".into(), steps: vec![(7, spans)] },
        ]);
        let events = trace["traceEvents"].as_array().unwrap();
        let complete: Vec<_> = events.iter().filter(|e| e["ph"] == "X").collect();
        assert_eq!(complete.len(), 2);
        assert_eq!(complete[0]["name"], "forward");
        assert_eq!((complete[0]["pid"].as_u64(), complete[0]["tid"].as_u64()), (Some(1), Some(0)));
        assert_eq!((complete[1]["tid"].as_u64(), complete[1]["args"]["step"].as_u64()), (Some(1), Some(7)));
    }
}
