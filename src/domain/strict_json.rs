//! JSON read strictly, with errors a person can act on. Every request type refuses fields it
//! does not know (`#[serde(deny_unknown_fields)]`); this module turns serde's messages into a
//! [`FieldError`] whose field is the path in the body (`learner.lamda`, `labels[0].action`)
//! and whose message says what is wrong in words: `unknown field; did you mean lambda?`,
//! `is missing`, `invalid type: integer 2, expected …`. The HTTP API reads every body through
//! here, and `apprentice runs create` its spec files.

use serde::de::DeserializeOwned;
use serde_path_to_error::{Path, Segment};

use super::error::FieldError;

/// `T` from the bytes of a JSON document, or the error naming where it went wrong.
pub fn from_slice<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, FieldError> {
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    let failed = match serde_path_to_error::deserialize(&mut deserializer) {
        Ok(value) => {
            return match deserializer.end() {
                Ok(()) => Ok(value),
                Err(e) => Err(FieldError::new(
                    "body",
                    format!(
                        "the JSON is not well formed: {} after the value (line {}, column {})",
                        without_position(&e.to_string()),
                        e.line(),
                        e.column()
                    ),
                )),
            }
        }
        Err(e) => e,
    };
    // serde_json calls some wrong types syntax ("expected value" for a number where an enum's
    // object belongs): read as a JSON value, well-formed JSON gets the type's own message.
    // Only a refused request pays for the second reading.
    if failed.inner().is_syntax() {
        if let Ok(value) = serde_json::from_slice(bytes) {
            return from_value(value);
        }
    }
    Err(field_error(failed.path(), failed.inner()))
}

/// `T` from a parsed JSON value, or the error naming where it went wrong.
pub fn from_value<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, FieldError> {
    serde_path_to_error::deserialize(value).map_err(|e| field_error(e.path(), e.inner()))
}

/// The path as the body writes it: `labels[0].action`; empty at the top.
fn path_text(path: &Path) -> String {
    let mut text = String::new();
    for segment in path.iter() {
        match segment {
            Segment::Seq { index } => text.push_str(&format!("[{index}]")),
            Segment::Map { key } | Segment::Enum { variant: key } => {
                if !text.is_empty() {
                    text.push('.');
                }
                text.push_str(key);
            }
            Segment::Unknown => {}
        }
    }
    text
}

/// serde_json's message without the ` at line 1 column 60` it ends with: the field says where.
fn without_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(at) if message[at..].contains(" column ") => message[..at].to_string(),
        _ => message.to_string(),
    }
}

/// The words between backticks in `message`, in order.
fn quoted(message: &str) -> Vec<&str> {
    message.split('`').skip(1).step_by(2).collect()
}

/// `parent.child`, unless the path already ends at `child` (serde_path_to_error records the
/// key of an unknown field before the field is refused).
fn join(parent: &str, child: &str) -> String {
    if parent.is_empty() {
        child.to_string()
    } else if parent == child || parent.ends_with(&format!(".{child}")) {
        parent.to_string()
    } else {
        format!("{parent}.{child}")
    }
}

fn field_error(path: &Path, err: &serde_json::Error) -> FieldError {
    let at = path_text(path);
    let message = without_position(&err.to_string());
    if err.is_syntax() || err.is_eof() {
        let where_ = if at.is_empty() { "body" } else { &at };
        let (line, column) = (err.line(), err.column());
        return FieldError::new(
            where_,
            format!("the JSON is not well formed: {message} (line {line}, column {column})"),
        );
    }
    from_message(&at, &message)
}

/// serde's message about the value at `at` (a path; empty at the top) as a field error: an
/// unknown field or kind with the one meant, a missing field named. The query strings of the
/// HTTP API go through here too.
pub fn from_message(at: &str, message: &str) -> FieldError {
    if let Some(rest) = message.strip_prefix("unknown field ") {
        let words = quoted(rest);
        if let Some((given, known)) = words.split_first() {
            return FieldError::new(join(at, given), unknown("field", given, known));
        }
    }
    if let Some(rest) = message.strip_prefix("unknown variant ") {
        let words = quoted(rest);
        if let Some((given, known)) = words.split_first() {
            let where_ = if at.is_empty() { "body" } else { at };
            return FieldError::new(
                where_,
                format!("`{given}`: {}", unknown("variant", given, known)),
            );
        }
    }
    if let Some(rest) = message.strip_prefix("missing field ") {
        if let Some(name) = quoted(rest).first() {
            return FieldError::new(join(at, name), "is missing");
        }
    }
    FieldError::new(
        if at.is_empty() { "body" } else { at },
        super::error::clip_quoted(message),
    )
}

/// `unknown field; did you mean lambda?`, or the known names when none is close.
fn unknown(what: &str, given: &str, known: &[&str]) -> String {
    match closest(given, known) {
        Some(meant) => format!("unknown {what}; did you mean {meant}?"),
        None if known.is_empty() => format!("unknown {what}; none is expected here"),
        None => format!("unknown {what}; expected one of {}", known.join(", ")),
    }
}

/// The known name `given` is most likely a slip of: within two edits (one for short names),
/// or one that `given` begins or ends, the nearest first.
pub fn closest<'a>(given: &str, known: &[&'a str]) -> Option<&'a str> {
    let given = given.to_ascii_lowercase();
    known
        .iter()
        .map(|&name| (strsim::damerau_levenshtein(&given, name), name))
        .filter(|&(edits, name)| {
            let allowed = if name.len() <= 4 { 1 } else { 2 };
            edits <= allowed || (given.len() >= 3 && name.starts_with(&given))
        })
        .min_by_key(|&(edits, _)| edits)
        .map(|(_, name)| name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{RunSpec, Validation};

    fn spec_error(json: &str) -> FieldError {
        from_slice::<RunSpec>(json.as_bytes()).expect_err("refused")
    }

    const SPEC: &str = r#""name":"n","observation_dim":2,"action_space":{"discrete":{"n":2}},"algorithm":"dagger","learner":{"kind":"logistic"},"quota":{"steps":10},"iterations":2"#;

    #[test]
    fn an_unknown_field_is_named_with_the_one_meant() {
        let err = spec_error(&format!(
            r#"{{{SPEC},"bta":{{"kind":"constant","beta":0.5}}}}"#
        ));
        assert_eq!(err.field, "bta");
        assert_eq!(err.message, "unknown field; did you mean beta?");
        let err = spec_error(&format!(r#"{{{SPEC},"evaluation_episode":5}}"#));
        assert_eq!(
            err.message, "unknown field; did you mean evaluation_episodes?",
            "{err}"
        );
    }

    #[test]
    fn an_unknown_field_inside_a_tagged_kind_is_named_by_its_path() {
        let json = SPEC.replace(
            r#""learner":{"kind":"logistic"}"#,
            r#""learner":{"kind":"ridge","lamda":3}"#,
        );
        let err = spec_error(&format!("{{{json}}}"));
        assert_eq!(err.field, "learner.lamda", "{err}");
        assert_eq!(err.message, "unknown field; did you mean lambda?");
    }

    #[test]
    fn a_typo_of_a_required_field_names_the_typo_not_the_missing_field() {
        let json = SPEC.replace(r#""iterations":2"#, r#""iteratons":2"#);
        let err = spec_error(&format!("{{{json}}}"));
        assert_eq!(
            (err.field.as_str(), err.message.as_str()),
            ("iteratons", "unknown field; did you mean iterations?")
        );
    }

    #[test]
    fn a_missing_field_says_it_is_missing() {
        let json = SPEC.replace(r#""observation_dim":2,"#, "");
        let err = spec_error(&format!("{{{json}}}"));
        assert_eq!(
            (err.field.as_str(), err.message.as_str()),
            ("observation_dim", "is missing")
        );
    }

    #[test]
    fn a_wrong_kind_and_a_wrong_type_name_their_field() {
        let err = from_slice::<Validation>(br#"{"source":"workrs"}"#).expect_err("refused");
        assert_eq!(err.field, "source");
        assert!(err.message.contains("did you mean workers?"), "{err}");
        let err = from_slice::<Vec<crate::domain::Action>>(br#"[{"discrete":1},2]"#)
            .expect_err("refused");
        assert_eq!(err.field, "[1]");
        assert!(err.message.contains("invalid type: integer `2`"), "{err}");
    }

    #[test]
    fn a_syntax_error_says_where_and_names_the_field_being_read() {
        let err = spec_error(r#"{"name":"n","observation_dim":}"#);
        assert_eq!(err.field, "observation_dim", "{err}");
        assert!(
            err.message.starts_with("the JSON is not well formed"),
            "{err}"
        );
        assert!(err.message.contains("column 31"), "{err}");
        let err = from_slice::<Validation>(b"{} x").expect_err("trailing");
        assert_eq!(err.field, "body");
    }

    #[test]
    fn closest_takes_near_slips_and_nothing_far() {
        let known = ["beta", "learner", "iterations", "seed"];
        assert_eq!(closest("bta", &known), Some("beta"));
        assert_eq!(closest("Learner", &known), Some("learner"));
        assert_eq!(closest("iter", &known), Some("iterations"));
        assert_eq!(closest("colour", &known), None);
    }
}
