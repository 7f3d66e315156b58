//! The service's limits on what clients send, each with the reason for its number, and the
//! checks of names and metadata shared by the use cases.

use super::error::{ServiceError, ServiceResult};

/// Longest name (subjects, sessions, token labels), in characters: a person's or a trial's name
/// with room to spare, and short enough for a dashboard list and a file name.
pub const MAX_NAME_CHARS: usize = 200;
/// Largest subject metadata, as compact JSON: free notes, body measurements, device serials; a
/// record of 16 KiB is pages of text, while unbounded metadata would let one request grow every
/// subject listing by megabytes.
pub const MAX_METADATA_BYTES: usize = 16 << 10;
/// Largest coordinate a client may give (an initial position), metres: a thousand kilometres is
/// beyond any site, and keeps every sum of positions far from overflowing.
pub const MAX_COORDINATE_M: f64 = 1e6;
/// Most session ids one training or evaluation request may name.
pub const MAX_SESSION_IDS: usize = 10_000;
/// Most subjects a gateway token may be bound to (a gateway serves a crew, a site at most).
pub const MAX_TOKEN_SUBJECTS: usize = 10_000;

/// A name: 1 to [`MAX_NAME_CHARS`] characters, not blank, no control characters (a CR or LF in
/// a name would break the `Content-Disposition` of a download, and no name needs one).
pub fn check_name(field: &str, name: &str) -> ServiceResult<()> {
    let n = name.chars().count();
    // Blank as JSON Schema's `\s` reads it (the document's pattern): Unicode white space and
    // U+FEFF.
    let blank = name.chars().all(|c| c.is_whitespace() || c == '\u{feff}');
    if blank || n > MAX_NAME_CHARS {
        return Err(ServiceError::invalid(
            field,
            format!("{field} must be 1 to {MAX_NAME_CHARS} characters, not blank (got {n})"),
        ));
    }
    if let Some(c) = name.chars().find(|c| c.is_control()) {
        return Err(ServiceError::invalid(
            field,
            format!(
                "{field} must not contain control characters (found U+{:04X})",
                c as u32
            ),
        ));
    }
    Ok(())
}

/// Metadata: a JSON object of at most [`MAX_METADATA_BYTES`] as compact JSON.
pub fn check_metadata(m: &serde_json::Value) -> ServiceResult<()> {
    if !m.is_object() {
        return Err(ServiceError::invalid(
            "metadata",
            "metadata must be a JSON object",
        ));
    }
    let n = m.to_string().len();
    if n > MAX_METADATA_BYTES {
        return Err(ServiceError::TooLarge {
            field: "metadata".into(),
            message: format!("metadata is {n} bytes as JSON; at most {MAX_METADATA_BYTES}"),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_refuse_control_characters_blanks_and_length() {
        assert!(check_name("name", "walk 1").is_ok());
        assert!(check_name("name", "ünïcödé").is_ok());
        assert!(check_name("name", "a\r\nb").is_err());
        assert!(check_name("name", "  ").is_err());
        assert!(check_name("name", &"x".repeat(201)).is_err());
        assert!(check_name("name", &"é".repeat(200)).is_ok());
    }

    #[test]
    fn metadata_is_an_object_of_bounded_size() {
        assert!(check_metadata(&serde_json::json!({"a": 1})).is_ok());
        assert!(check_metadata(&serde_json::json!([1])).is_err());
        let big = serde_json::json!({ "a": "x".repeat(MAX_METADATA_BYTES) });
        assert!(matches!(
            check_metadata(&big),
            Err(ServiceError::TooLarge { .. })
        ));
    }
}
