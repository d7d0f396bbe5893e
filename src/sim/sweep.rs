//! The seeded sweep (`hvs sweep`): a scenario's random starts and random start/target pairs,
//! their counts optionally resized, each run with every method.

use std::path::PathBuf;

use crate::config::{Method, Scenario};
use crate::sim::lockstep::SimError;
use crate::sim::runs::{self, RunResult};

/// A resize the scenario cannot take.
#[derive(Debug, thiserror::Error)]
#[error("{file}: has no {section} section to resize")]
pub struct NoSection {
    pub file: PathBuf,
    pub section: &'static str,
}

/// Sets the number of random starts and of random pairs (None: as in the file).
pub fn resize(
    scenario: &mut Scenario,
    starts: Option<u32>,
    pairs: Option<u32>,
) -> Result<(), NoSection> {
    let file = scenario.file.clone();
    let spec = &mut scenario.spec;
    for (section, n, count) in [
        (
            "random_starts",
            starts,
            spec.random_starts.as_mut().map(|r| &mut r.count),
        ),
        (
            "random_pairs",
            pairs,
            spec.random_pairs.as_mut().map(|r| &mut r.count),
        ),
    ] {
        match (n, count) {
            (Some(n), Some(count)) => *count = n,
            (Some(_), None) => {
                return Err(NoSection {
                    file: file.clone(),
                    section,
                })
            }
            _ => {}
        }
    }
    Ok(())
}

/// Every run of the scenario with each of `methods` on `workers` threads, in method order;
/// `progress` after every iteration of any run.
pub fn sweep(
    scenario: &Scenario,
    methods: &[Method],
    workers: usize,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<RunResult>, SimError> {
    let specs = runs::run_specs(scenario);
    let mut results = Vec::with_capacity(specs.len() * methods.len());
    for &method in methods {
        results.extend(runs::run_many(scenario, method, &specs, workers, progress)?);
    }
    Ok(results)
}
