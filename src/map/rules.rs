//! German traffic rules as Lanelet2's `traffic_rules.create(Germany, participant)` applies them: passability of
//! lanelets (subtype table, `participant:*` overrides, driving direction and `one_way`), and lane changes (line
//! type table and the `lane_change*` tags, with the behaviour of the lanelet2 1.2.3 package).

use super::lanelet::{Bound, LaneletMap};
use super::osm::Tags;

/// Road users of the rules.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Participant {
    Vehicle,
    Pedestrian,
    Bicycle,
}

impl Participant {
    pub fn name(self) -> &'static str {
        match self {
            Participant::Vehicle => "vehicle",
            Participant::Pedestrian => "pedestrian",
            Participant::Bicycle => "bicycle",
        }
    }
}

/// A lanelet in one of its directions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct LaneletRef {
    pub index: u32,
    pub inverted: bool,
}

impl LaneletRef {
    pub fn invert(self) -> LaneletRef {
        LaneletRef {
            index: self.index,
            inverted: !self.inverted,
        }
    }
}

/// Lanelet2's `Attribute::asBool`: `0`/`1`, then `true`/`yes`, `false`/`no`.
pub fn as_bool(v: &str) -> Option<bool> {
    match v {
        "1" | "true" | "yes" => Some(true),
        "0" | "false" | "no" => Some(false),
        _ => None,
    }
}

/// Attributes in Lanelet2's order (a `std::map`: lexicographic keys).
fn sorted(tags: &Tags) -> Vec<(&str, &str)> {
    let mut v: Vec<(&str, &str)> = tags.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
    v.sort_by(|a, b| a.0.cmp(b.0));
    v
}

fn has_override(tags: &Tags, prefix: &str) -> bool {
    tags.iter().any(|(k, _)| k.starts_with(prefix))
}

/// The first attribute (in key order) whose key is a prefix of `over` (and at least as long as `prefix`), as a
/// bool, else `default`.
fn get_override(tags: &Tags, prefix: &str, over: &str, default: bool) -> bool {
    for (k, v) in sorted(tags) {
        if k.len() >= prefix.len() && over.starts_with(k) {
            return as_bool(v).unwrap_or(default);
        }
    }
    default
}

fn attr<'t>(tags: &'t Tags, k: &str) -> Option<&'t str> {
    tags.iter()
        .find(|(key, _)| key == k)
        .map(|(_, v)| v.as_str())
}

/// Participants allowed on a lanelet subtype (prefix match on the participant name).
fn subtype_allows(subtype: &str, p: Participant) -> bool {
    let allowed: &[&str] = match subtype {
        "" => &["vehicle"],
        "road" => &["vehicle", "bicycle"],
        "highway" => &["vehicle"],
        "bicycle_lane" => &["bicycle"],
        "play_street" => &["pedestrian", "bicycle", "vehicle"],
        "emergency_lane" => &["vehicle:emergency"],
        "exit" => &["pedestrian", "bicycle", "vehicle"],
        "walkway" | "crosswalk" | "stairs" => &["pedestrian"],
        "shared_walkway" => &["pedestrian", "bicycle"],
        _ => &[],
    };
    allowed.iter().any(|a| p.name().starts_with(a))
}

fn is_driving_dir(tags: &Tags, inverted: bool, p: Participant) -> bool {
    if !inverted {
        return true;
    }
    if let Some(one_way) = attr(tags, "one_way").and_then(as_bool) {
        return !one_way;
    }
    if has_override(tags, "one_way") {
        return !get_override(tags, "one_way", &format!("one_way:{}", p.name()), true);
    }
    p == Participant::Pedestrian
}

/// `canPass(lanelet)` for a participant.
pub fn can_pass(map: &LaneletMap, ll: LaneletRef, p: Participant) -> bool {
    let tags = &map.lanelets[ll.index as usize].tags;
    if !is_driving_dir(tags, ll.inverted, p) {
        return false;
    }
    if has_override(tags, "participant") {
        return get_override(
            tags,
            "participant",
            &format!("participant:{}", p.name()),
            false,
        );
    }
    subtype_allows(attr(tags, "subtype").unwrap_or(""), p)
}

/// Left and right bounds of a lanelet direction.
pub fn bounds(map: &LaneletMap, ll: LaneletRef) -> (Bound, Bound) {
    let l = &map.lanelets[ll.index as usize];
    if ll.inverted {
        (l.right.invert(), l.left.invert())
    } else {
        (l.left, l.right)
    }
}

/// Lanelet2's `leftOf(a, b)`: `a` is directly left of `b` (they share the bound in the same direction).
pub fn left_of(map: &LaneletMap, a: LaneletRef, b: LaneletRef) -> bool {
    bounds(map, a).1 == bounds(map, b).0
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ChangeType {
    None,
    ToLeft,
    ToRight,
    Both,
}

fn lane_change_type(map: &LaneletMap, b: Bound) -> ChangeType {
    let ls = &map.linestrings[b.ls as usize];
    let tags = &ls.tags;
    let flag = |k: &str| attr(tags, k).and_then(as_bool).unwrap_or(false);
    let hardcoded = if attr(tags, "lane_change").is_some() {
        Some(if flag("lane_change") {
            ChangeType::Both
        } else {
            ChangeType::None
        })
    } else if attr(tags, "lane_change:left").is_some() && flag("lane_change:left") {
        Some(if flag("lane_change:right") {
            ChangeType::Both
        } else {
            ChangeType::ToLeft
        })
    } else if attr(tags, "lane_change:right").is_some() {
        Some(if flag("lane_change:right") {
            ChangeType::ToRight
        } else {
            ChangeType::None
        })
    } else {
        None
    };
    let t = hardcoded.unwrap_or_else(|| match ls.kind() {
        ("line_thin" | "line_thick", "dashed") => ChangeType::Both,
        ("line_thin" | "line_thick", "dashed_solid") => ChangeType::ToRight,
        ("line_thin" | "line_thick", "solid_dashed") => ChangeType::ToLeft,
        _ => ChangeType::None,
    });
    // The table is relative to the way's direction; a bound used inverted swaps the sides.
    match (t, b.inverted) {
        (ChangeType::ToLeft, true) => ChangeType::ToRight,
        (ChangeType::ToRight, true) => ChangeType::ToLeft,
        (t, _) => t,
    }
}

/// `canChangeLane(from, to)` for vehicles.
pub fn can_change_lane(map: &LaneletMap, from: LaneletRef, to: LaneletRef) -> bool {
    let p = Participant::Vehicle;
    if !can_pass(map, from, p) || !can_pass(map, to, p) {
        return false;
    }
    let is_left = if left_of(map, from, to) {
        true
    } else if !left_of(map, to, from) {
        return false;
    } else {
        false
    };
    let (lb, rb) = bounds(map, from);
    let t = lane_change_type(map, if is_left { rb } else { lb });
    if is_left {
        matches!(t, ChangeType::Both | ChangeType::ToRight)
    } else {
        matches!(t, ChangeType::Both | ChangeType::ToLeft)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_follow_lanelet2() {
        let t = |kv: &[(&str, &str)]| -> Tags {
            kv.iter()
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        };
        assert!(!get_override(
            &t(&[("participant:vehicle", "no")]),
            "participant",
            "participant:vehicle",
            false
        ));
        assert!(get_override(
            &t(&[("participant:vehicle", "yes")]),
            "participant",
            "participant:vehicle",
            false
        ));
        assert!(!get_override(
            &t(&[("participant:bicycle", "yes")]),
            "participant",
            "participant:vehicle",
            false
        ));
        assert!(has_override(
            &t(&[("participant:bicycle", "yes")]),
            "participant"
        ));
        assert!(is_driving_dir(
            &t(&[("one_way", "no")]),
            true,
            Participant::Vehicle
        ));
        assert!(!is_driving_dir(
            &t(&[("one_way", "maybe")]),
            true,
            Participant::Vehicle
        ));
        assert!(is_driving_dir(
            &t(&[("one_way:vehicle", "no")]),
            true,
            Participant::Vehicle
        ));
        assert!(!is_driving_dir(&t(&[]), true, Participant::Vehicle));
        assert!(is_driving_dir(&t(&[]), true, Participant::Pedestrian));
        assert!(
            subtype_allows("road", Participant::Bicycle)
                && !subtype_allows("road", Participant::Pedestrian)
        );
    }
}
