//! The unified action space, slot table v1.
//!
//! One model is trained on many robots, so every embodiment's action and
//! state vectors are scattered into one fixed layout of named slots; a mask
//! says which slots an embodiment fills. A single-arm robot fills the right
//! arm by convention (configurable per source). The table is versioned: slots
//! are only ever appended in a new version, so codes trained on v1 stay valid.

/// Version tag recorded in manifests and stats.
pub const SLOT_TABLE_VERSION: &str = "v1";

/// (group, count, meaning) — expanded to `group.0 .. group.{count-1}`.
const GROUPS: &[(&str, usize, &str)] = &[
    (
        "left_arm",
        7,
        "left arm joint positions, shoulder to wrist (rad)",
    ),
    (
        "right_arm",
        7,
        "right arm joint positions, shoulder to wrist (rad)",
    ),
    ("left_gripper", 1, "left parallel gripper opening"),
    ("right_gripper", 1, "right parallel gripper opening"),
    ("left_hand", 6, "left dexterous hand joints"),
    ("right_hand", 6, "right dexterous hand joints"),
    ("left_ee_pos", 3, "left end-effector position x, y, z (m)"),
    (
        "left_ee_quat",
        4,
        "left end-effector orientation quaternion x, y, z, w",
    ),
    ("right_ee_pos", 3, "right end-effector position x, y, z (m)"),
    (
        "right_ee_quat",
        4,
        "right end-effector orientation quaternion x, y, z, w",
    ),
    ("head", 2, "head yaw, pitch"),
    ("waist", 2, "waist pitch, lift"),
    ("base", 3, "mobile base velocity vx, vy, wz"),
];

/// Number of slots in table v1.
pub const NUM_SLOTS: usize = 49;

/// All slot names in order (`left_arm.0`, ...).
pub fn slot_names() -> Vec<String> {
    GROUPS
        .iter()
        .flat_map(|(g, n, _)| (0..*n).map(move |i| format!("{g}.{i}")))
        .collect()
}

/// The table as (first slot index, group, count, meaning), for docs and `inspect`.
pub fn groups() -> Vec<(usize, &'static str, usize, &'static str)> {
    let mut at = 0;
    GROUPS
        .iter()
        .map(|&(g, n, m)| {
            let row = (at, g, n, m);
            at += n;
            row
        })
        .collect()
}

/// Index of one slot name.
pub fn slot_index(name: &str) -> Option<usize> {
    let (group, idx) = name.rsplit_once('.')?;
    let idx: usize = idx.parse().ok()?;
    let mut at = 0;
    for (g, n, _) in GROUPS {
        if *g == group {
            return (idx < *n).then_some(at + idx);
        }
        at += n;
    }
    None
}

/// Resolve a config's slot list into slot indices, one per input dimension.
/// Entries are slot names (`left_arm.3`), inclusive ranges (`left_arm.0-6`),
/// or `skip` for an input dimension that is dropped. Returns `None` entries
/// for skipped dimensions.
pub fn resolve(entries: &[String]) -> Result<Vec<Option<usize>>, String> {
    let mut out = Vec::new();
    let mut used = std::collections::BTreeSet::new();
    for e in entries {
        if e == "skip" {
            out.push(None);
            continue;
        }
        let names: Vec<String> = match e.rsplit_once('.') {
            Some((g, r)) if r.contains('-') => {
                let (a, b) = r.split_once('-').expect("contains '-'");
                let (a, b): (usize, usize) = match (a.parse(), b.parse()) {
                    (Ok(a), Ok(b)) if a <= b => (a, b),
                    _ => return Err(format!("{e:?}: a range is written group.A-B with A <= B")),
                };
                (a..=b).map(|i| format!("{g}.{i}")).collect()
            }
            _ => vec![e.clone()],
        };
        for n in names {
            let idx = slot_index(&n).ok_or_else(|| {
                format!(
                    "unknown slot {n:?}; slot table {SLOT_TABLE_VERSION} groups are {}",
                    GROUPS
                        .iter()
                        .map(|(g, c, _)| format!("{g}.0-{}", c - 1))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })?;
            if !used.insert(idx) {
                return Err(format!("slot {n:?} is mapped twice"));
            }
            out.push(Some(idx));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_consistent() {
        let names = slot_names();
        assert_eq!(names.len(), NUM_SLOTS);
        for (i, n) in names.iter().enumerate() {
            assert_eq!(slot_index(n), Some(i), "{n}");
        }
        assert_eq!(slot_index("left_arm.7"), None);
        assert_eq!(slot_index("base.2"), Some(48));
    }

    #[test]
    fn resolves_ranges_and_skips() {
        let r = resolve(&[
            "right_arm.0-2".into(),
            "skip".into(),
            "right_gripper.0".into(),
        ])
        .unwrap();
        assert_eq!(r, vec![Some(7), Some(8), Some(9), None, Some(15)]);
        assert!(resolve(&["left_arm.0-7".into()])
            .unwrap_err()
            .contains("unknown slot"));
        assert!(resolve(&["head.0".into(), "head.0".into()])
            .unwrap_err()
            .contains("twice"));
        assert!(resolve(&["head.1-0".into()]).is_err());
    }
}
