//! Where a run's time went, graph by graph: the wall time and the input pixels of every session
//! run, summed, so that a report can say how much of a scene's time the network took and how
//! many pixels it computed for each pixel of the scene (tile margins, upscaled passes, the
//! mirrored run of a left-right CBEM), and leave the rest to the post-processing.

use std::time::Duration;

/// One graph's runs, summed.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct GraphSpend {
    /// Session runs.
    pub runs: usize,
    /// Input pixels over all runs, in megapixels.
    pub mpx: f64,
    /// Wall time of the runs (inputs, the run, reading the outputs back), in milliseconds.
    pub ms: f64,
}

impl GraphSpend {
    /// Adds one run on `pixels` input pixels that took `took`.
    pub fn add(&mut self, pixels: usize, took: Duration) {
        self.runs += 1;
        self.mpx += pixels as f64 / 1e6;
        self.ms += took.as_secs_f64() * 1e3;
    }

    /// What was added after `before` was taken.
    pub fn since(&self, before: &GraphSpend) -> GraphSpend {
        GraphSpend {
            runs: self.runs - before.runs,
            mpx: self.mpx - before.mpx,
            ms: self.ms - before.ms,
        }
    }
}

/// Every graph of a model folder, summed since the engine was loaded.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Spent {
    /// The core cascade, at every scale and for both views.
    pub core: GraphSpend,
    /// The seeded last-stage graph (the upscaled pass with `last`).
    pub core_last: GraphSpend,
    /// The CBEM graph.
    pub cbem: GraphSpend,
}

impl Spent {
    /// What was spent after `before` was taken (one job on a reused engine).
    pub fn since(&self, before: &Spent) -> Spent {
        Spent {
            core: self.core.since(&before.core),
            core_last: self.core_last.since(&before.core_last),
            cbem: self.cbem.since(&before.cbem),
        }
    }

    /// Milliseconds in all graphs together.
    pub fn graph_ms(&self) -> f64 {
        self.core.ms + self.core_last.ms + self.cbem.ms
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_runs_and_takes_differences() {
        let mut s = Spent::default();
        s.core.add(1_000_000, Duration::from_millis(1500));
        let before = s;
        s.core.add(500_000, Duration::from_millis(700));
        s.cbem.add(250_000, Duration::from_millis(100));
        let d = s.since(&before);
        assert_eq!(d.core.runs, 1);
        assert!((d.core.mpx - 0.5).abs() < 1e-12);
        assert!((d.core.ms - 700.0).abs() < 1e-9);
        assert_eq!(d.cbem.runs, 1);
        assert_eq!(d.core_last, GraphSpend::default());
        assert!((s.graph_ms() - 2300.0).abs() < 1e-9);
    }
}
