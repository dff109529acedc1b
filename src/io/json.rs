//! JSON artifacts without silent nulls: serde_json writes a non-finite `f64` as `null`, which
//! the typed readers of a later stage then refuse (`invalid type: null, expected f64`). Every
//! artifact goes through [`to_json`], which refuses to serialise a non-finite number and names
//! the field that holds it (an explicit "not available" is an `Option` set to `None`).

use serde::Serialize;

/// Serialises `value` as JSON (pretty-printed when `pretty`), or fails naming the first
/// non-finite number, e.g. `points[12].residual_rms_px = NaN`.
pub fn to_json<T: Serialize + ?Sized>(value: &T, pretty: bool) -> std::io::Result<Vec<u8>> {
    let tree = serde_value::to_value(value).map_err(|e| std::io::Error::other(e.to_string()))?;
    let mut path = String::new();
    if let Some(bad) = first_non_finite(&tree, &mut path) {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("non-finite number `{bad}` refused: not written as JSON (it would read back as null)"),
        ));
    }
    let out = if pretty { serde_json::to_vec_pretty(value) } else { serde_json::to_vec(value) };
    out.map_err(|e| std::io::Error::other(e.to_string()))
}

/// The path and value of the first non-finite number in a serialised tree.
fn first_non_finite(v: &serde_value::Value, path: &mut String) -> Option<String> {
    use serde_value::Value;
    match v {
        Value::F64(x) if !x.is_finite() => Some(format!("{path} = {x}")),
        Value::F32(x) if !x.is_finite() => Some(format!("{path} = {x}")),
        Value::Option(Some(inner)) | Value::Newtype(inner) => first_non_finite(inner, path),
        Value::Seq(items) => {
            let len = path.len();
            for (i, item) in items.iter().enumerate() {
                path.push_str(&format!("[{i}]"));
                if let Some(b) = first_non_finite(item, path) {
                    return Some(b);
                }
                path.truncate(len);
            }
            None
        }
        Value::Map(m) => {
            let len = path.len();
            for (k, item) in m {
                let key = match k {
                    Value::String(s) => s.clone(),
                    other => format!("{other:?}"),
                };
                if !path.is_empty() {
                    path.push('.');
                }
                path.push_str(&key);
                if let Some(b) = first_non_finite(item, path) {
                    return Some(b);
                }
                path.truncate(len);
            }
            None
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct P {
        name: &'static str,
        v: Vec<[f64; 2]>,
        o: Option<f64>,
    }

    #[test]
    fn refuses_non_finite_numbers_and_names_them() {
        let ok = P { name: "a", v: vec![[1.0, 2.0]], o: None };
        let bytes = to_json(&ok, false).unwrap();
        assert_eq!(String::from_utf8(bytes).unwrap(), r#"{"name":"a","v":[[1.0,2.0]],"o":null}"#);
        let bad = P { name: "a", v: vec![[1.0, 2.0], [3.0, f64::NAN]], o: None };
        let e = to_json(&bad, true).unwrap_err().to_string();
        assert!(e.contains("v[1][1] = NaN"), "{e}");
        let inf = vec![P { name: "b", v: vec![], o: Some(f64::INFINITY) }];
        let e = to_json(&inf, false).unwrap_err().to_string();
        assert!(e.contains("[0].o = inf"), "{e}");
        // serde_json values (reports built with json!) hold no NaN: they pass.
        assert!(to_json(&serde_json::json!({"a": [1, 2.5, null]}), false).is_ok());
    }
}
