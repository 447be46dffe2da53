//! Track files in the INTERACTION dataset's CSV layout, for tools and tests:
//! `track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad, length, width` (header required,
//! columns in any order). `track_id`, `timestamp_ms`, `agent_type`, `x` and `y` are required; the others may be
//! absent or empty (INTERACTION's pedestrian files have no heading or size): a missing velocity is 0, a missing
//! heading is the direction of the velocity (0 when standing), a missing size is 4.5 m x 1.8 m. Track ids may be
//! integers or `P<n>` (pedestrians: the id becomes `-n`, so it cannot collide with a vehicle id).
//!
//! One recording may come as several files (INTERACTION's `vehicle_tracks_NNN.csv` and `pedestrian_tracks_NNN.csv`):
//! [`Tracks::read_list`] takes them comma-separated and merges them into one scene ([`Tracks::merge`]).

use std::borrow::Cow;
use std::fmt;
use std::path::Path;

use trajgraph::scene::{AgentState, Frame};

/// Largest track file accepted.
pub const MAX_TRACK_BYTES: u64 = 1 << 30;

/// Why a track file was refused: the line (1-based) and what is wrong.
#[derive(Debug)]
pub enum TrackError {
    Io {
        path: String,
        source: std::io::Error,
    },
    TooLarge {
        bytes: u64,
        limit: u64,
    },
    Parse {
        line: usize,
        problem: String,
    },
}

impl fmt::Display for TrackError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TrackError::Io { path, source } => write!(f, "{path}: {source}"),
            TrackError::TooLarge { bytes, limit } => write!(
                f,
                "track file of {bytes} bytes exceeds the limit of {limit}"
            ),
            TrackError::Parse { line, problem } => write!(f, "track file line {line}: {problem}"),
        }
    }
}

impl std::error::Error for TrackError {}

/// One row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackRow {
    pub id: i64,
    pub timestamp_ms: i64,
    /// Index into [`Tracks::classes`].
    pub class: usize,
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    pub yaw: f64,
    pub length: f64,
    pub width: f64,
}

/// A parsed track file: rows sorted by (timestamp, id).
#[derive(Clone, Debug, Default)]
pub struct Tracks {
    pub rows: Vec<TrackRow>,
    pub classes: Vec<String>,
}

const COLUMNS: [&str; 11] = [
    "track_id",
    "frame_id",
    "timestamp_ms",
    "agent_type",
    "x",
    "y",
    "vx",
    "vy",
    "psi_rad",
    "length",
    "width",
];

impl Tracks {
    pub fn read(path: &Path) -> Result<Tracks, TrackError> {
        let io = |source| TrackError::Io {
            path: path.display().to_string(),
            source,
        };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len > MAX_TRACK_BYTES {
            return Err(TrackError::TooLarge {
                bytes: len,
                limit: MAX_TRACK_BYTES,
            });
        }
        let bytes = trajgraph::tensorfile::read_capped(path, MAX_TRACK_BYTES).map_err(io)?;
        // A UTF-8 byte order mark (spreadsheet exports) is not part of the header.
        let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(&bytes);
        let text = std::str::from_utf8(bytes).map_err(|e| TrackError::Parse {
            line: 1 + bytes[..e.valid_up_to()]
                .iter()
                .filter(|&&b| b == b'\n')
                .count(),
            problem: "not UTF-8".into(),
        })?;
        Tracks::parse(text)
    }

    /// Reads the comma-separated track files of one recording (`vehicles.csv,pedestrians.csv`; a single path
    /// without a comma is one file) and merges them with [`Tracks::merge`]. A file that fails names itself.
    pub fn read_list(paths: &str) -> Result<Tracks, TrackError> {
        let mut parts = Vec::new();
        for p in paths.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let t = Tracks::read(Path::new(p)).map_err(|e| match e {
                TrackError::Parse { line, problem } => TrackError::Parse {
                    line,
                    problem: format!("{p}: {problem}"),
                },
                other => other,
            })?;
            parts.push(t);
        }
        if parts.is_empty() {
            return Err(TrackError::Parse {
                line: 0,
                problem: format!("no track file in {paths:?}"),
            });
        }
        Tracks::merge(parts)
    }

    /// One scene from several track files: rows of all of them, classes unified by name, sorted by
    /// (timestamp, id). Two files with a row of the same track id at the same timestamp are refused (the ids of
    /// a recording's files must be distinct, as INTERACTION's `P<n>` pedestrian ids are).
    pub fn merge(parts: Vec<Tracks>) -> Result<Tracks, TrackError> {
        let mut out = Tracks::default();
        let mut by_name = std::collections::HashMap::<String, usize>::new();
        for part in parts {
            let remap: Vec<usize> = part
                .classes
                .iter()
                .map(|c| {
                    *by_name.entry(c.clone()).or_insert_with(|| {
                        out.classes.push(c.clone());
                        out.classes.len() - 1
                    })
                })
                .collect();
            out.rows.extend(part.rows.into_iter().map(|mut r| {
                r.class = remap[r.class];
                r
            }));
        }
        out.rows.sort_by_key(|r| (r.timestamp_ms, r.id));
        out.check_unique()?;
        Ok(out)
    }

    fn check_unique(&self) -> Result<(), TrackError> {
        match self
            .rows
            .windows(2)
            .find(|w| w[0].timestamp_ms == w[1].timestamp_ms && w[0].id == w[1].id)
        {
            Some(w) => Err(TrackError::Parse {
                line: 0,
                problem: format!("track {} has two rows at {} ms", w[0].id, w[0].timestamp_ms),
            }),
            None => Ok(()),
        }
    }

    pub fn parse(text: &str) -> Result<Tracks, TrackError> {
        let perr = |line: usize, problem: String| TrackError::Parse { line, problem };
        let mut lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty());
        let (_, header) = lines
            .next()
            .ok_or_else(|| perr(1, "empty file (a header line is required)".into()))?;
        let names = split_fields(header).map_err(|e| perr(1, e.into()))?;
        let mut col = [None; COLUMNS.len()];
        for (i, n) in names.iter().enumerate() {
            if let Some(k) = COLUMNS.iter().position(|c| *c == n.as_ref()) {
                if col[k].is_some() {
                    return Err(perr(1, format!("column {n:?} appears twice")));
                }
                col[k] = Some(i);
            }
        }
        for (k, req) in [
            (0, "track_id"),
            (2, "timestamp_ms"),
            (3, "agent_type"),
            (4, "x"),
            (5, "y"),
        ] {
            if col[k].is_none() {
                return Err(perr(1, format!("no {req} column (header: {header:?})")));
            }
        }
        let mut t = Tracks::default();
        // Class name -> index into `t.classes`: a file may name many classes (hostile input: 100k of them).
        let mut class_index = std::collections::HashMap::<String, usize>::new();
        for (ln, line) in lines {
            let line_no = ln + 1;
            let fields = split_fields(line).map_err(|e| perr(line_no, e.into()))?;
            if fields.len() != names.len() {
                return Err(perr(
                    line_no,
                    format!("{} fields, the header has {}", fields.len(), names.len()),
                ));
            }
            let get = |k: usize| {
                col[k]
                    .map(|i| fields[i].as_ref())
                    .filter(|f: &&str| !f.is_empty())
            };
            let num = |k: usize| -> Result<Option<f64>, TrackError> {
                match get(k) {
                    None => Ok(None),
                    Some(v) => v
                        .parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .map(Some)
                        .ok_or_else(|| {
                            perr(
                                line_no,
                                format!("{} {v:?} is not a finite number", COLUMNS[k]),
                            )
                        }),
                }
            };
            let need = |k: usize| -> Result<f64, TrackError> {
                num(k)?.ok_or_else(|| perr(line_no, format!("{} is empty", COLUMNS[k])))
            };
            let raw_id = get(0).ok_or_else(|| perr(line_no, "track_id is empty".into()))?;
            let id = match raw_id.strip_prefix('P') {
                Some(n) => n.parse::<i64>().ok().filter(|&n| n > 0).map(|n| -n),
                None => raw_id.parse::<i64>().ok().filter(|&n| n >= 0),
            }
            .ok_or_else(|| {
                perr(
                    line_no,
                    format!("track_id {raw_id:?} is not a non-negative integer or P<n>"),
                )
            })?;
            let ts = get(2)
                .and_then(|v| v.parse::<i64>().ok())
                .filter(|v| (0..1 << 50).contains(v))
                .ok_or_else(|| {
                    perr(line_no, "timestamp_ms is not a non-negative integer".into())
                })?;
            let class_name = get(3).ok_or_else(|| perr(line_no, "agent_type is empty".into()))?;
            let class = match class_index.get(class_name) {
                Some(&c) => c,
                None => {
                    t.classes.push(class_name.to_string());
                    class_index.insert(class_name.to_string(), t.classes.len() - 1);
                    t.classes.len() - 1
                }
            };
            let (x, y) = (need(4)?, need(5)?);
            let (vx, vy) = (num(6)?.unwrap_or(0.0), num(7)?.unwrap_or(0.0));
            let yaw = num(8)?.unwrap_or(if vx.hypot(vy) > 0.0 {
                vy.atan2(vx)
            } else {
                0.0
            });
            let (length, width) = (
                num(9)?.unwrap_or(trajgraph::scene::DEFAULT_LENGTH_M),
                num(10)?.unwrap_or(trajgraph::scene::DEFAULT_WIDTH_M),
            );
            t.rows.push(TrackRow {
                id,
                timestamp_ms: ts,
                class,
                x,
                y,
                vx,
                vy,
                yaw,
                length,
                width,
            });
        }
        t.rows.sort_by_key(|r| (r.timestamp_ms, r.id));
        t.check_unique()?;
        Ok(t)
    }

    /// Bounding box `[xmin, ymin, xmax, ymax]` of the positions of rows between `from_ms` and `to_ms`
    /// (inclusive); `None` without such rows.
    pub fn bbox(&self, from_ms: i64, to_ms: i64) -> Option<[f64; 4]> {
        let pts: Vec<[f64; 2]> = self
            .rows
            .iter()
            .filter(|r| r.timestamp_ms >= from_ms && r.timestamp_ms <= to_ms)
            .map(|r| [r.x, r.y])
            .collect();
        (!pts.is_empty()).then(|| trajgraph::map::geometry::bbox(&pts))
    }

    /// The distinct timestamps, ascending.
    pub fn timestamps(&self) -> Vec<i64> {
        let mut ts: Vec<i64> = self.rows.iter().map(|r| r.timestamp_ms).collect();
        ts.dedup();
        ts
    }

    /// The rows at one timestamp as agent states (appended to `out`, cleared first).
    pub fn states_at<'a>(&'a self, timestamp_ms: i64, out: &mut Vec<AgentState<'a>>) {
        out.clear();
        let lo = self.rows.partition_point(|r| r.timestamp_ms < timestamp_ms);
        for r in self.rows[lo..]
            .iter()
            .take_while(|r| r.timestamp_ms == timestamp_ms)
        {
            out.push(AgentState {
                id: r.id,
                class: &self.classes[r.class],
                x: r.x,
                y: r.y,
                vx: r.vx,
                vy: r.vy,
                yaw: r.yaw,
                length: r.length,
                width: r.width,
            });
        }
    }

    /// The state of track `id` at `timestamp_ms`, if it has a row then.
    pub fn row(&self, id: i64, timestamp_ms: i64) -> Option<&TrackRow> {
        let lo = self
            .rows
            .partition_point(|r| (r.timestamp_ms, r.id) < (timestamp_ms, id));
        self.rows
            .get(lo)
            .filter(|r| r.timestamp_ms == timestamp_ms && r.id == id)
    }

    /// Writes tracks in the layout this module reads (all eleven columns).
    pub fn to_csv(&self) -> String {
        let mut s = COLUMNS.join(",");
        s.push('\n');
        let ts = self.timestamps();
        for r in &self.rows {
            let frame = ts.binary_search(&r.timestamp_ms).unwrap_or(0) + 1;
            let id = if r.id < 0 {
                format!("P{}", -r.id)
            } else {
                r.id.to_string()
            };
            s.push_str(&format!(
                "{id},{frame},{},{},{:.3},{:.3},{:.3},{:.3},{:.4},{:.2},{:.2}\n",
                r.timestamp_ms,
                self.classes[r.class],
                r.x,
                r.y,
                r.vx,
                r.vy,
                r.yaw,
                r.length,
                r.width
            ));
        }
        s
    }
}

/// Row indices of each track, ascending in time: for looking up futures.
#[derive(Clone, Debug, Default)]
pub struct TrackIndex {
    by_id: std::collections::BTreeMap<i64, Vec<u32>>,
}

impl TrackIndex {
    pub fn new(t: &Tracks) -> TrackIndex {
        let mut by_id: std::collections::BTreeMap<i64, Vec<u32>> =
            std::collections::BTreeMap::new();
        for (i, r) in t.rows.iter().enumerate() {
            by_id.entry(r.id).or_default().push(i as u32);
        }
        TrackIndex { by_id }
    }

    /// Position of track `id` at `when_ms`: its row then, or the linear interpolation between the rows on either
    /// side; `None` outside the track's time span.
    pub fn position_at(&self, t: &Tracks, id: i64, when_ms: i64) -> Option<[f64; 2]> {
        let rows = self.by_id.get(&id)?;
        let k = rows.partition_point(|&i| t.rows[i as usize].timestamp_ms < when_ms);
        let after = &t.rows[*rows.get(k)? as usize];
        if after.timestamp_ms == when_ms {
            return Some([after.x, after.y]);
        }
        let before = &t.rows[rows[k.checked_sub(1)?] as usize];
        let w = (when_ms - before.timestamp_ms) as f64
            / (after.timestamp_ms - before.timestamp_ms) as f64;
        Some([
            before.x + (after.x - before.x) * w,
            before.y + (after.y - before.y) * w,
        ])
    }
}

/// A frame of agent states borrowed from `states`, at `timestamp_ms`.
pub fn frame<'a>(timestamp_ms: i64, states: &'a [AgentState<'a>]) -> Frame<'a> {
    Frame {
        timestamp_us: timestamp_ms * 1000,
        agents: states,
    }
}

/// One CSV record's fields, trimmed. A field in double quotes may hold commas, and `""` inside it is one quote
/// (RFC 4180); a record is one line (track files have no line breaks inside fields). Written here rather than
/// taken from the csv crate: this is all the track format needs, and the runtime crate's dependencies stay the
/// customer's crates.
fn split_fields(line: &str) -> Result<Vec<Cow<'_, str>>, &'static str> {
    let mut out = Vec::new();
    let mut rest = line;
    loop {
        let t = rest.trim_start();
        let Some(mut q) = t.strip_prefix('"') else {
            match t.find(',') {
                Some(i) => {
                    out.push(Cow::Borrowed(t[..i].trim()));
                    rest = &t[i + 1..];
                    continue;
                }
                None => {
                    out.push(Cow::Borrowed(t.trim()));
                    return Ok(out);
                }
            }
        };
        let mut value = String::new();
        loop {
            let i = q.find('"').ok_or("a quoted field has no closing quote")?;
            value.push_str(&q[..i]);
            q = &q[i + 1..];
            match q.strip_prefix('"') {
                Some(r) => {
                    value.push('"');
                    q = r;
                }
                None => break,
            }
        }
        out.push(Cow::Owned(value.trim().to_string()));
        let after = q.trim_start();
        if after.is_empty() {
            return Ok(out);
        }
        rest = after
            .strip_prefix(',')
            .ok_or("text after a quoted field's closing quote")?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VEHICLES: &str =
        "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n\
        1,1,100,car,10.0,5.0,1.0,0.0,0.0,4.1,1.7\n\
        1,2,200,car,10.1,5.0,1.0,0.0,0.0,4.1,1.7\n";
    const PEDESTRIANS: &str = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy\n\
        P4,1,100,pedestrian/bicycle,3.0,4.0,0.0,1.0\n\
        P4,2,200,pedestrian/bicycle,3.0,4.1,0.0,1.0\n";

    #[test]
    fn interaction_vehicle_and_pedestrian_files_merge_into_one_scene() {
        let t = Tracks::merge(vec![
            Tracks::parse(VEHICLES).unwrap(),
            Tracks::parse(PEDESTRIANS).unwrap(),
        ])
        .unwrap();
        assert_eq!(t.classes, ["car", "pedestrian/bicycle"]);
        assert_eq!(t.timestamps(), [100, 200]);
        let mut states = Vec::new();
        t.states_at(100, &mut states);
        let ids: Vec<i64> = states.iter().map(|s| s.id).collect();
        assert_eq!(ids, [-4, 1]);
        assert_eq!(states[0].class, "pedestrian/bicycle");
        // No heading column: the direction of the velocity.
        assert!((states[0].yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn merging_a_file_with_itself_is_refused_as_duplicate_rows() {
        let e = Tracks::merge(vec![
            Tracks::parse(VEHICLES).unwrap(),
            Tracks::parse(VEHICLES).unwrap(),
        ])
        .unwrap_err();
        assert!(e.to_string().contains("two rows"), "{e}");
    }

    #[test]
    fn read_list_names_the_failing_file() {
        let dir = std::env::temp_dir().join(format!("trajgraph-tracks-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (a, b) = (dir.join("v.csv"), dir.join("p.csv"));
        std::fs::write(&a, VEHICLES).unwrap();
        std::fs::write(
            &b,
            "track_id,timestamp_ms,agent_type,x,y\nP1,100,pedestrian,nan,0\n",
        )
        .unwrap();
        let list = format!("{},{}", a.display(), b.display());
        let e = Tracks::read_list(&list).unwrap_err().to_string();
        assert!(e.contains("p.csv") && e.contains("finite"), "{e}");
        std::fs::write(&b, PEDESTRIANS).unwrap();
        assert_eq!(Tracks::read_list(&list).unwrap().rows.len(), 4);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn quoted_fields_may_hold_commas_and_quotes() {
        let t = Tracks::parse(
            "\"track_id\",timestamp_ms,agent_type,x,y\n\
             \"7\", 100 ,\"car, \"\"compact\"\"\",1.5,\"2\"\n\
             P3,100,\"pedestrian/bicycle\",0,0\n",
        )
        .unwrap();
        assert_eq!(t.rows.len(), 2);
        assert_eq!(t.classes, ["car, \"compact\"", "pedestrian/bicycle"]);
        let car = t.rows.iter().find(|r| r.id == 7).unwrap();
        assert_eq!((car.x, car.y, car.timestamp_ms), (1.5, 2.0, 100));
        assert_eq!(
            split_fields("a,,b,").unwrap(),
            ["a", "", "b", ""].map(Cow::Borrowed).to_vec()
        );
    }

    #[test]
    fn a_broken_quote_names_its_line() {
        let e =
            Tracks::parse("track_id,timestamp_ms,agent_type,x,y\n1,100,\"car,1,2\n").unwrap_err();
        assert!(
            e.to_string().contains("line 2") && e.to_string().contains("closing quote"),
            "{e}"
        );
        let e = Tracks::parse("track_id,timestamp_ms,agent_type,x,y\n1,100,\"car\"x,1,2\n")
            .unwrap_err();
        assert!(e.to_string().contains("after a quoted field"), "{e}");
    }

    #[test]
    fn many_distinct_classes_parse_in_linear_time() {
        let mut s = String::from("track_id,timestamp_ms,agent_type,x,y\n");
        for i in 0..100_000 {
            s.push_str(&format!("{i},100,class{i},0,0\n"));
        }
        let t = Tracks::parse(&s).unwrap();
        assert_eq!(t.classes.len(), 100_000);
        assert_eq!(t.rows[99_999].class, 99_999);
    }
}
