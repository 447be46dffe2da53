//! Fault injection on real INTERACTION traffic (issue 36): what perception and deployments really produce, each
//! with its documented behaviour (docs/predictor.md, "Faults"). A 3 s stream of a real recording at 10 Hz runs
//! through two predictors with the shipped model, one clean and one with the fault; the agents the fault does not
//! touch get the same forecast bits in both, and the fault is counted where the policy says.

#[path = "support/data.rs"]
mod data;

use std::collections::BTreeMap;
use std::path::PathBuf;

use trajgraph::map::compiled::CompiledMap;
use trajgraph::predictor::{Forecasts, Predictor, PredictorOptions, PushReport};
use trajgraph::scene::{AgentState, Frame};
use trajgraph::weights::Weights;
use trajgraph_tools::tracks::Tracks;

const LOCATION: &str = "DR_USA_Intersection_MA";
/// The stream: 272.0 s to 275.0 s of recording 000 (15 agents seen throughout), predicted at 275.0 s.
const FROM_MS: i64 = 272_000;
const TO_MS: i64 = 275_000;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn weights() -> Weights {
    Weights::open(&root().join("weights/interaction.tgw")).unwrap()
}

struct Scene {
    map: CompiledMap,
    /// Frames of the stream: (timestamp in µs, agents).
    frames: Vec<(i64, Vec<AgentState<'static>>)>,
}

fn scene() -> Option<Scene> {
    let rec = format!("recorded_trackfiles/{LOCATION}");
    data::interaction(&format!("{rec}/pedestrian_tracks_000.csv"))?;
    let root = data::interaction(&format!("maps/{LOCATION}.osm"))?;
    let osm = root.join(format!("maps/{LOCATION}.osm"));
    let dir = root.join(&rec);
    let tracks = Tracks::read_list(&format!(
        "{},{}",
        dir.join("vehicle_tracks_000.csv").display(),
        dir.join("pedestrian_tracks_000.csv").display()
    ))
    .unwrap();
    let map =
        trajgraph::map::open_for_model(&osm, Some((0.0, 0.0)), &weights().config().graph.anchors)
            .unwrap();
    let mut frames = Vec::new();
    let mut states = Vec::new();
    for t in tracks
        .timestamps()
        .into_iter()
        .filter(|&t| (FROM_MS..=TO_MS).contains(&t))
    {
        tracks.states_at(t, &mut states);
        // 'static class names: the model's class table maps these names.
        let owned: Vec<AgentState<'static>> = states
            .iter()
            .map(|s| AgentState {
                class: class_name(s.class),
                ..*s
            })
            .collect();
        frames.push((t * 1000, owned));
    }
    assert_eq!(frames.len(), 31, "a 10 Hz stream");
    Some(Scene { map, frames })
}

fn class_name(c: &str) -> &'static str {
    match c {
        "car" => "car",
        "truck" => "truck",
        "pedestrian/bicycle" => "pedestrian/bicycle",
        "pedestrian" => "pedestrian",
        "bicycle" => "bicycle",
        other => Box::leak(other.to_string().into_boxed_str()),
    }
}

fn predictor(s: &Scene) -> Predictor {
    Predictor::new(s.map.clone(), weights(), PredictorOptions::default()).unwrap()
}

/// Every forecast of the last predict, by track id: the bits of every probability and pose.
fn forecasts(p: &mut Predictor) -> BTreeMap<i64, Vec<u64>> {
    let f = p.predict().unwrap();
    f.iter()
        .map(|a| {
            let mut bits = Vec::new();
            for m in a.modes() {
                bits.push(u64::from(m.probability.to_bits()));
                for q in m.path {
                    bits.extend([q.x.to_bits(), q.y.to_bits(), q.heading.to_bits()]);
                }
            }
            (a.track_id(), bits)
        })
        .collect()
}

/// Each agent's top-mode endpoint and the distance it covers, by track id.
fn top_ends(f: &Forecasts) -> BTreeMap<i64, (f64, f64, f64)> {
    f.iter()
        .map(|a| {
            let m = a.mode(0);
            let (first, last) = (m.path[0], *m.path.last().unwrap());
            let len = (last.x - first.x).hypot(last.y - first.y);
            (a.track_id(), (last.x, last.y, len))
        })
        .collect()
}

/// Streams the scene with `fault` applied to each frame (index, timestamp, agents); returns the push reports.
fn stream(
    p: &mut Predictor,
    s: &Scene,
    mut fault: impl FnMut(usize, &mut i64, &mut Vec<AgentState<'static>>),
) -> Vec<PushReport> {
    let mut reports = Vec::new();
    for (k, (t, agents)) in s.frames.iter().enumerate() {
        let (mut t, mut agents) = (*t, agents.clone());
        fault(k, &mut t, &mut agents);
        reports.push(
            p.push(&Frame {
                timestamp_us: t,
                agents: &agents,
            })
            .unwrap(),
        );
    }
    reports
}

fn clean(s: &Scene) -> BTreeMap<i64, Vec<u64>> {
    let mut p = predictor(s);
    stream(&mut p, s, |_, _, _| {});
    forecasts(&mut p)
}

fn ghost(id: i64, x: f64, y: f64) -> AgentState<'static> {
    AgentState {
        id,
        class: "car",
        x,
        y,
        vx: 8.0,
        vy: 0.0,
        yaw: 0.0,
        length: 4.5,
        width: 1.8,
    }
}

/// Ghost detections far away (300 m, 1 km, 10 km from the traffic, and on the farthest lane segment of the map,
/// which no off-map rule catches): the other agents' forecasts do not change by a bit, and the ghost is counted
/// (off the map at push, or outside the crop at predict).
#[test]
fn a_ghost_detection_does_not_blind_the_scene() {
    let Some(s) = scene() else { return };
    let want = clean(&s);
    assert!(want.len() >= 10, "{} agents", want.len());
    let last = &s.frames.last().unwrap().1;
    let (cx, cy) = (
        last.iter().map(|a| a.x).sum::<f64>() / last.len() as f64,
        last.iter().map(|a| a.y).sum::<f64>() / last.len() as f64,
    );
    let far_segment = s
        .map
        .segment
        .iter()
        .max_by(|a, b| {
            let d = |p: &[f64; 4]| (p[0] - cx).hypot(p[1] - cy);
            d(a).total_cmp(&d(b))
        })
        .unwrap();
    let places = [
        ("300 m", cx + 300.0, cy),
        ("1 km", cx + 1000.0, cy),
        ("10 km", cx, cy - 10_000.0),
        ("the farthest lane", far_segment[0], far_segment[1]),
    ];
    for (what, x, y) in places {
        let mut p = predictor(&s);
        // The ghost appears for the last second of the stream, as a tracker's phantom does.
        let reports = stream(&mut p, &s, |k, _, agents| {
            if k >= 20 {
                agents.push(ghost(999_999, x, y));
            }
        });
        let got = forecasts(&mut p);
        let f = p.forecasts();
        assert!(f.map_nodes() > 0, "{what}: no map context");
        let counted = reports.last().unwrap().off_map + f.outside_crop();
        if got.contains_key(&999_999) {
            // On the map and inside the scene's crop: a ghost there is an agent like any other (nothing tells
            // them apart), and it moves the centre of the crop (the agents' bounding box). The others' top modes
            // stay within 5% of their length (or 0.5 m); measured: 1.23 m of a 48.8 m forecast at worst. Not the
            // 1% the far ghosts keep: docs/reliability.md lists it as open.
            assert_eq!(what, "the farthest lane", "{what}: the ghost was forecast");
            assert_eq!(counted, 0);
            let mut clean = predictor(&s);
            stream(&mut clean, &s, |_, _, _| {});
            let clean = top_ends(clean.predict().unwrap());
            let faulty = top_ends(f);
            let mut worst = 0.0f64;
            for (id, &(x, y, len)) in &clean {
                let (gx, gy, _) = faulty[id];
                let moved = (gx - x).hypot(gy - y);
                worst = worst.max(moved / len.max(1.0));
                assert!(
                    moved <= (0.05 * len).max(0.5),
                    "{what}: track {id}'s top-mode endpoint moved {moved:.2} m of {len:.1} m"
                );
            }
            println!(
                "{what}: the others' top-mode endpoints moved {:.1}% at worst",
                100.0 * worst
            );
        } else {
            assert_eq!(counted, 1, "{what}: the ghost is counted once");
            assert_eq!(got, want, "{what}: forecasts of real agents changed");
        }
    }
}

/// A known track teleports 60 m for one frame (between two grid times) and comes back: that observation is left
/// out and counted as a jump, the track keeps its history, and at the end every forecast is the clean one.
#[test]
fn a_teleporting_track_is_left_out_for_that_frame() {
    let Some(s) = scene() else { return };
    let want = clean(&s);
    let victim = s.frames.last().unwrap().1[0].id;
    let mut p = predictor(&s);
    // Frame 27 is 12.7 s: not on the 0.5 s grid of the prediction at 13.0 s.
    let reports = stream(&mut p, &s, |k, _, agents| {
        if k == 27 {
            let a = agents.iter_mut().find(|a| a.id == victim).unwrap();
            a.x += 60.0;
        }
    });
    assert_eq!((reports[27].jumped, reports[27].invalid), (1, 1));
    assert!(reports
        .iter()
        .enumerate()
        .all(|(k, r)| k == 27 || r.jumped == 0));
    assert_eq!(forecasts(&mut p), want);
}

/// A track id reused for an agent of another class: the new agent starts a track of its own instead of
/// inheriting the old one's motion (a car's history made a 1 m/s walker's forecast run 48.6 m in 6 s).
#[test]
fn a_reused_track_id_starts_afresh() {
    let Some(s) = scene() else { return };
    let last = &s.frames.last().unwrap().1;
    let car = last
        .iter()
        .filter(|a| a.class == "car")
        .max_by(|a, b| a.vx.hypot(a.vy).total_cmp(&b.vx.hypot(b.vy)))
        .unwrap();
    assert!(car.vx.hypot(car.vy) > 3.0, "a moving car");
    let walker = AgentState {
        id: car.id,
        class: "pedestrian/bicycle",
        vx: 1.0,
        vy: 0.0,
        yaw: 0.0,
        length: f64::NAN,
        width: f64::NAN,
        ..*car
    };
    let mut p = predictor(&s);
    stream(&mut p, &s, |k, _, agents| {
        if k == 30 {
            let a = agents.iter_mut().find(|a| a.id == walker.id).unwrap();
            *a = walker;
        }
    });
    let f = p.predict().unwrap();
    let a = f.iter().find(|a| a.track_id() == walker.id).unwrap();
    assert_eq!(a.class(), "pedestrian/bicycle");
    let end = a.mode(0).path.last().unwrap();
    let travelled = (end.x - walker.x).hypot(end.y - walker.y);
    assert!(
        travelled < 20.0,
        "the walker's top mode runs {travelled:.1} m in 6 s"
    );
}

/// Timestamps at the ends of i64: a frame at i64::MIN and then the stream at its own times. The gap saturates
/// instead of wrapping, so the stray frame is forgotten and the forecasts are the clean stream's.
#[test]
fn a_frame_at_i64_min_is_a_gap_not_a_wrap() {
    let Some(s) = scene() else { return };
    let want = clean(&s);
    let mut p = predictor(&s);
    let first = &s.frames[0].1;
    let r = p
        .push(&Frame {
            timestamp_us: i64::MIN,
            agents: first,
        })
        .unwrap();
    assert_eq!(r.accepted, first.len());
    let reports = stream(&mut p, &s, |_, _, _| {});
    assert_eq!(reports[0].interval_us, i64::MAX, "saturated");
    assert!(reports[0].implausible_interval);
    assert_eq!(forecasts(&mut p), want);
}

/// A clock jump of an hour: flagged, every track restarts, and the frame's forecasts are those of a fresh
/// predictor given that frame alone.
#[test]
fn a_clock_jump_restarts_every_track() {
    let Some(s) = scene() else { return };
    let hour = 3_600_000_000;
    let mut p = predictor(&s);
    let reports = stream(&mut p, &s, |k, t, _| {
        if k == 30 {
            *t += hour;
        }
    });
    assert!(reports[30].implausible_interval);
    assert!(reports[..30].iter().all(|r| !r.implausible_interval));
    let got = forecasts(&mut p);
    let (t, agents) = s.frames.last().unwrap();
    let mut fresh = predictor(&s);
    fresh
        .push(&Frame {
            timestamp_us: t + hour,
            agents,
        })
        .unwrap();
    assert_eq!(got, forecasts(&mut fresh));
}

/// Forecasts after streaming `s` with `fault` applied.
fn streamed(
    s: &Scene,
    fault: impl FnMut(usize, &mut i64, &mut Vec<AgentState<'static>>),
) -> (Vec<PushReport>, BTreeMap<i64, Vec<u64>>) {
    let mut p = predictor(s);
    let reports = stream(&mut p, s, fault);
    (reports, forecasts(&mut p))
}

/// A track that drops out for 2 s (longer than `max_gap_us`, 1 s) and comes back starts afresh: every forecast
/// is the one of a stream in which that agent first appears when it comes back.
#[test]
fn a_track_back_from_a_long_dropout_starts_afresh() {
    let Some(s) = scene() else { return };
    let victim = s.frames[0].1[0].id;
    assert!(s.frames[25].1.iter().any(|a| a.id == victim));
    let (_, got) = streamed(&s, |k, _, agents| {
        if (5..25).contains(&k) {
            agents.retain(|a| a.id != victim);
        }
    });
    let (_, want) = streamed(&s, |k, _, agents| {
        if k < 25 {
            agents.retain(|a| a.id != victim);
        }
    });
    assert!(got.contains_key(&victim));
    assert_eq!(got, want);
}

/// A short dropout (0.5 s, within `max_gap_us`) keeps the track and its history (interpolated across the gap):
/// every other agent's top-mode endpoint stays within 1% of its forecast length (or 0.5 m) of the clean one, and
/// the track's own forecast keeps a mode within 1 m of its clean top mode's endpoint.
#[test]
fn a_track_back_from_a_short_dropout_keeps_its_history() {
    let Some(s) = scene() else { return };
    let victim = s.frames[0].1[0].id;
    let endpoints = |f: &Forecasts| -> BTreeMap<i64, Vec<(f64, f64, f64)>> {
        f.iter()
            .map(|a| {
                let ends = a
                    .modes()
                    .map(|m| {
                        let (first, last) = (m.path[0], *m.path.last().unwrap());
                        (last.x, last.y, (last.x - first.x).hypot(last.y - first.y))
                    })
                    .collect();
                (a.track_id(), ends)
            })
            .collect()
    };
    let mut p = predictor(&s);
    stream(&mut p, &s, |_, _, _| {});
    let want = endpoints(p.predict().unwrap());
    let mut p = predictor(&s);
    let reports = stream(&mut p, &s, |k, _, agents| {
        if (20..25).contains(&k) {
            agents.retain(|a| a.id != victim);
        }
    });
    assert!(reports.iter().all(|r| r.restarted == 0 && r.jumped == 0));
    let got = endpoints(p.predict().unwrap());
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (id, clean) in &want {
        let (x, y, len) = clean[0];
        if *id == victim {
            let nearest = got[id]
                .iter()
                .map(|&(gx, gy, _)| (gx - x).hypot(gy - y))
                .fold(f64::INFINITY, f64::min);
            assert!(
                nearest <= 1.0,
                "track {id} (the one that dropped out): nearest mode ends {nearest:.2} m away"
            );
            continue;
        }
        let (gx, gy, _) = got[id][0];
        let moved = (gx - x).hypot(gy - y);
        assert!(
            moved <= (0.01 * len).max(0.5),
            "track {id}: the top-mode endpoint moved {moved:.2} m of a {len:.1} m forecast"
        );
    }
}

/// Two far-apart tracks swap ids: at the swap each observation is a position jump and left out; the next frame
/// confirms it (two observations that agree with each other, not with the history), and both tracks restart from
/// those two. Every forecast then equals that of a stream in which the two agents first appear, swapped, at the
/// swap.
#[test]
fn swapped_track_ids_are_caught_as_jumps_then_restart() {
    let Some(s) = scene() else { return };
    let at = 20;
    let now = &s.frames[at].1;
    let present = |id: i64| {
        s.frames[at - 1..]
            .iter()
            .all(|(_, f)| f.iter().any(|x| x.id == id))
    };
    let (a, b, apart) = now
        .iter()
        .flat_map(|a| now.iter().map(move |b| (a, b)))
        .filter(|(a, b)| a.id < b.id && present(a.id) && present(b.id))
        .map(|(a, b)| (a.id, b.id, (a.x - b.x).hypot(a.y - b.y)))
        .max_by(|x, y| x.2.total_cmp(&y.2))
        .unwrap();
    assert!(apart > 30.0, "the pair is {apart:.1} m apart");
    let swap = |agents: &mut Vec<AgentState<'static>>| {
        for x in agents.iter_mut() {
            if x.id == a {
                x.id = b;
            } else if x.id == b {
                x.id = a;
            }
        }
    };
    let (reports, got) = streamed(&s, |k, _, agents| {
        if k >= at {
            swap(agents);
        }
    });
    for (k, r) in reports.iter().enumerate() {
        let want = match k {
            k if k == at => (2, 0),
            k if k == at + 1 => (0, 2),
            _ => (0, 0),
        };
        assert_eq!(
            (r.jumped, r.restarted),
            want,
            "frame {k}: (jumped, restarted)"
        );
    }
    let (_, want) = streamed(&s, |k, _, agents| {
        if k < at {
            agents.retain(|x| x.id != a && x.id != b);
        } else {
            swap(agents);
        }
    });
    assert_eq!(got, want);
}

/// Timestamps in another unit than µs: milliseconds make every interval 100 µs, nanoseconds 100 s; both are
/// flagged on every frame (`implausible_interval`). Nanoseconds also restart every track each frame, so the
/// forecasts are those of a fresh predictor given the last frame alone.
#[test]
fn timestamps_in_the_wrong_unit_are_flagged_on_every_frame() {
    let Some(s) = scene() else { return };
    let (ms, _) = streamed(&s, |_, t, _| *t /= 1000);
    assert!(ms[1..]
        .iter()
        .all(|r| r.implausible_interval && r.interval_us == 100));
    let (ns, got) = streamed(&s, |_, t, _| *t *= 1000);
    assert!(ns[1..].iter().all(|r| r.implausible_interval));
    let (t, agents) = s.frames.last().unwrap();
    let mut fresh = predictor(&s);
    fresh
        .push(&Frame {
            timestamp_us: t * 1000,
            agents,
        })
        .unwrap();
    assert_eq!(got, forecasts(&mut fresh));
}
