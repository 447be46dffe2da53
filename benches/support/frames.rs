//! Every frame of a track file as (timestamp ms, agent states), prepared before timing (the caller's data, not
//! the measured work). Included with `#[path]` by the benches that stream simulated traffic.

use trajgraph::scene::AgentState;
use trajgraph_tools::tracks::Tracks;

pub fn frames(tracks: &Tracks) -> Vec<(i64, Vec<AgentState<'_>>)> {
    tracks
        .timestamps()
        .into_iter()
        .map(|ms| {
            let mut v = Vec::new();
            tracks.states_at(ms, &mut v);
            (ms, v)
        })
        .collect()
}
