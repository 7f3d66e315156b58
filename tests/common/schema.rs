//! A small JSON Schema checker for `openapi/websocket-messages.schema.json`: the keywords that file
//! uses (`$ref` to `#/$defs/...`, `oneOf`, `type`, `const`, `enum`, `properties`, `required`,
//! `additionalProperties: false`, `items`, `minItems`, `maxItems`, `minimum`), enough to keep the documented
//! message formats and the service's messages from drifting apart.
#![allow(dead_code)]

use serde_json::Value;
use std::sync::OnceLock;

/// The committed schema document.
pub fn document() -> &'static Value {
    static DOC: OnceLock<Value> = OnceLock::new();
    DOC.get_or_init(|| {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/openapi/websocket-messages.schema.json"
        ))
        .expect("openapi/websocket-messages.schema.json");
        serde_json::from_str(&text).expect("the schema is JSON")
    })
}

fn type_ok(t: &str, v: &Value) -> bool {
    match t {
        "null" => v.is_null(),
        "boolean" => v.is_boolean(),
        "string" => v.is_string(),
        "number" => v.is_number(),
        "integer" => v.is_i64() || v.is_u64(),
        "array" => v.is_array(),
        "object" => v.is_object(),
        _ => panic!("schema: unknown type {t}"),
    }
}

/// Checks `v` against `schema`; the error names the path of the first problem.
pub fn check(v: &Value, schema: &Value, path: &str) -> Result<(), String> {
    let root = document();
    if let Some(r) = schema.get("$ref").and_then(Value::as_str) {
        let name = r.strip_prefix("#/$defs/").expect("local $ref");
        return check(v, &root["$defs"][name], path);
    }
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array) {
        let ok: Vec<usize> = (0..alts.len())
            .filter(|&i| check(v, &alts[i], path).is_ok())
            .collect();
        if ok.len() != 1 {
            return Err(format!(
                "{path}: matches {} of the {} alternatives: {v}",
                ok.len(),
                alts.len()
            ));
        }
    }
    match schema.get("type") {
        Some(Value::String(t)) if !type_ok(t, v) => return Err(format!("{path}: not {t}: {v}")),
        Some(Value::Array(ts)) if !ts.iter().any(|t| type_ok(t.as_str().unwrap(), v)) => {
            return Err(format!("{path}: none of {ts:?}: {v}"));
        }
        _ => {}
    }
    if let Some(c) = schema.get("const")
        && v != c
    {
        return Err(format!("{path}: expected {c}, got {v}"));
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array)
        && !e.contains(v)
    {
        return Err(format!("{path}: {v} not in {e:?}"));
    }
    if let (Some(min), Some(x)) = (schema.get("minimum").and_then(Value::as_f64), v.as_f64())
        && x < min
    {
        return Err(format!("{path}: {x} is below the minimum {min}"));
    }
    if let Some(obj) = v.as_object() {
        let props = schema.get("properties").and_then(Value::as_object);
        for r in schema
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            let r = r.as_str().unwrap();
            if !obj.contains_key(r) {
                return Err(format!("{path}: missing {r}"));
            }
        }
        for (k, val) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(s) => check(val, s, &format!("{path}.{k}"))?,
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return Err(format!("{path}: unexpected field {k}"));
                }
                None => {}
            }
        }
    }
    if let Some(a) = v.as_array() {
        if let Some(n) = schema.get("minItems").and_then(Value::as_u64)
            && (a.len() as u64) < n
        {
            return Err(format!("{path}: fewer than {n} items"));
        }
        if let Some(n) = schema.get("maxItems").and_then(Value::as_u64)
            && (a.len() as u64) > n
        {
            return Err(format!("{path}: more than {n} items"));
        }
        if let Some(items) = schema.get("items") {
            for (i, x) in a.iter().enumerate() {
                check(x, items, &format!("{path}[{i}]"))?;
            }
        }
    }
    Ok(())
}

/// Checks a message of one direction (`gateway_to_service`, `service_to_gateway`,
/// `operator_to_service`, `service_to_operator`).
pub fn check_message(direction: &str, v: &Value) -> Result<(), String> {
    let s = &document()["properties"][direction];
    assert!(!s.is_null(), "no direction {direction} in the schema");
    check(v, s, direction)
}

/// Panics unless `v` is a message the service may send on either socket.
pub fn assert_from_service(v: &Value) {
    let g = check_message("service_to_gateway", v);
    let o = check_message("service_to_operator", v);
    assert!(
        g.is_ok() || o.is_ok(),
        "a message the schema does not describe:\n  {}\n  {}",
        g.unwrap_err(),
        o.unwrap_err()
    );
}
