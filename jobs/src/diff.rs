//! Explaining a refused resume: which config fields changed, old -> new.

use serde_json::Value;

fn walk(path: &str, old: &Value, new: &Value, out: &mut Vec<String>) {
    match (old, new) {
        (Value::Object(a), Value::Object(b)) => {
            let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
            for k in keys {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                walk(
                    &p,
                    a.get(k).unwrap_or(&Value::Null),
                    b.get(k).unwrap_or(&Value::Null),
                    out,
                );
            }
        }
        (Value::Array(a), Value::Array(b)) if a.len() == b.len() => {
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                walk(&format!("{path}[{i}]"), x, y, out);
            }
        }
        (a, b) if a != b => {
            let short = |v: &Value| {
                let s = v.to_string();
                if s.len() > 80 {
                    format!("{}...", &s[..s.floor_char_boundary(77)])
                } else {
                    s
                }
            };
            out.push(format!("{path}: {} -> {}", short(a), short(b)));
        }
        _ => {}
    }
}

/// Human-readable list of differences between two configs ("a.b: 1 -> 2").
pub fn config_diff(old: &Value, new: &Value) -> Vec<String> {
    let mut out = Vec::new();
    walk("", old, new, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn names_changed_fields() {
        let a = json!({"chunk": {"horizon": 30, "stride": 1}, "sources": [{"path": "a"}]});
        let b = json!({"chunk": {"horizon": 16, "stride": 1}, "sources": [{"path": "b"}], "x": 1});
        assert_eq!(
            config_diff(&a, &b),
            vec![
                "chunk.horizon: 30 -> 16".to_string(),
                "sources[0].path: \"a\" -> \"b\"".to_string(),
                "x: null -> 1".to_string()
            ]
        );
        assert!(config_diff(&a, &a).is_empty());
    }
}
