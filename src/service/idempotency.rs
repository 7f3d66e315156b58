//! `Idempotency-Key` on the creating POSTs (subjects, sessions, training jobs, evaluations,
//! tokens), with the usual semantics: the same key with the same request answers the first
//! answer again, without creating anything; the same key with another request is refused (422).
//!
//! The claim is written in the same transaction as what the request creates, so a crash between
//! the commit and the response cannot lose it: the retry finds the created ids and answers from
//! them. The first answer itself is kept once it is sent. Records are scoped to the calling token
//! and kept for [`RETENTION_MS`].
//!
//! A created token's secret is not stored in the clear even here: it is sealed with a key derived
//! from the caller's own bearer token and the idempotency key, which the database does not hold
//! (it holds only SHA-256 of tokens). Sealing is a SHA-256 keystream (counter mode) XORed onto the
//! secret: one message per key, so the keystream is never reused.

use super::error::{ServiceError, ServiceResult};
use crate::storage::{IdemClaim, Store, StoreError};
use sha2::{Digest, Sha256};
use std::future::Future;

/// How long a key is remembered: a day covers any client's retry policy.
pub const RETENTION_MS: i64 = 24 * 3600 * 1000;
/// Longest key, in bytes (UUIDs are 36; Stripe allows 255).
pub const MAX_KEY_BYTES: usize = 255;

/// The key that seals a token secret in an idempotency record.
#[derive(Clone)]
pub struct SealKey([u8; 32]);

impl SealKey {
    /// From the caller's bearer token and the idempotency key.
    pub fn new(bearer: &str, key: &str) -> SealKey {
        let mut h = Sha256::new();
        h.update(b"posetrack idempotency seal\0");
        h.update(bearer.as_bytes());
        h.update(b"\0");
        h.update(key.as_bytes());
        SealKey(h.finalize().into())
    }

    fn keystream(&self, n: usize) -> Vec<u8> {
        let mut out = Vec::with_capacity(n + 32);
        let mut counter: u64 = 0;
        while out.len() < n {
            let mut h = Sha256::new();
            h.update(self.0);
            h.update(counter.to_le_bytes());
            out.extend_from_slice(&h.finalize());
            counter += 1;
        }
        out.truncate(n);
        out
    }
}

/// Seals a secret (hex of the XOR with the keystream).
pub fn seal(key: &SealKey, secret: &str) -> String {
    let ks = key.keystream(secret.len());
    secret
        .as_bytes()
        .iter()
        .zip(ks)
        .map(|(a, b)| format!("{:02x}", a ^ b))
        .collect()
}

/// Opens a sealed secret; `None` if it is not one sealed with this key.
pub fn unseal(key: &SealKey, sealed: &str) -> Option<String> {
    if !sealed.len().is_multiple_of(2) || !sealed.is_ascii() {
        return None;
    }
    let bytes: Option<Vec<u8>> = (0..sealed.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&sealed[i..i + 2], 16).ok())
        .collect();
    let bytes = bytes?;
    let ks = key.keystream(bytes.len());
    String::from_utf8(bytes.iter().zip(ks).map(|(a, b)| a ^ b).collect()).ok()
}

/// A creating request that carries an `Idempotency-Key`.
#[derive(Clone)]
pub struct IdemRequest {
    pub claim: IdemClaim,
    pub seal: SealKey,
}

/// Checks a key's form: 1 to 255 visible ASCII characters.
pub fn check_key(key: &str) -> ServiceResult<()> {
    if key.is_empty() || key.len() > MAX_KEY_BYTES || !key.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(ServiceError::invalid(
            "Idempotency-Key",
            format!("Idempotency-Key must be 1 to {MAX_KEY_BYTES} visible ASCII characters"),
        ));
    }
    Ok(())
}

/// The fingerprint of a request: SHA-256 over the route and the parts of its body (each
/// length-prefixed, so parts cannot run into each other).
pub fn fingerprint(route: &str, parts: &[&[u8]]) -> String {
    let mut h = Sha256::new();
    h.update((route.len() as u64).to_le_bytes());
    h.update(route.as_bytes());
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

impl IdemRequest {
    pub fn new(
        token_id: i64,
        bearer: &str,
        key: &str,
        route: &str,
        parts: &[&[u8]],
    ) -> ServiceResult<IdemRequest> {
        check_key(key)?;
        Ok(IdemRequest {
            claim: IdemClaim {
                token_id,
                key: key.to_string(),
                route: route.to_string(),
                fingerprint: fingerprint(route, parts),
                extra: serde_json::json!({}),
            },
            seal: SealKey::new(bearer, key),
        })
    }
}

/// An answer: status and JSON body.
pub type Answer = (u16, String);

/// What a key already has.
enum Prior {
    Nothing,
    Answered(Answer),
    /// Created, but the answer was never recorded (a crash between commit and response).
    Created(serde_json::Value),
}

async fn prior(store: &Store, r: &IdemRequest) -> ServiceResult<Prior> {
    let Some(rec) = store.idem_record(r.claim.token_id, &r.claim.key).await? else {
        return Ok(Prior::Nothing);
    };
    if rec.route != r.claim.route || rec.fingerprint != r.claim.fingerprint {
        return Err(ServiceError::IdempotencyMismatch(format!(
            "this Idempotency-Key was used for another request ({}); use a new key for a new \
             request",
            rec.route
        )));
    }
    Ok(match (rec.response, rec.resource) {
        (Some(a), _) => Prior::Answered(a),
        (None, Some(res)) => Prior::Created(res),
        (None, None) => Prior::Nothing,
    })
}

/// Runs a creating request at most once per key. `create` does the work with the claim to write
/// in its transaction; `render` answers from the created ids of an earlier attempt whose answer
/// was never recorded. Without a key, `create` runs with no claim. Returns the answer and whether
/// it is a replay.
pub async fn run<C, CF, R, RF>(
    store: &Store,
    req: Option<IdemRequest>,
    create: C,
    render: R,
) -> ServiceResult<(Answer, bool)>
where
    C: FnOnce(Option<IdemRequest>) -> CF,
    CF: Future<Output = ServiceResult<Answer>>,
    R: FnOnce(serde_json::Value, IdemRequest) -> RF,
    RF: Future<Output = ServiceResult<Answer>>,
{
    let Some(r) = req else {
        return Ok((create(None).await?, false));
    };
    store.idem_purge(RETENTION_MS).await?;
    match prior(store, &r).await? {
        Prior::Answered(a) => return Ok((a, true)),
        Prior::Created(res) => {
            let a = render(res, r.clone()).await?;
            store
                .idem_answer(r.claim.token_id, &r.claim.key, a.0, &a.1)
                .await?;
            return Ok((a, true));
        }
        Prior::Nothing => {}
    }
    match create(Some(r.clone())).await {
        Ok(a) => {
            if let Err(e) = store
                .idem_answer(r.claim.token_id, &r.claim.key, a.0, &a.1)
                .await
            {
                // The claim is committed with the resource; a retry renders from it.
                tracing::warn!(error = %e, "recording an idempotent answer failed");
            }
            Ok((a, false))
        }
        // A concurrent request with the same key committed first: answer as it did.
        Err(ServiceError::Store(StoreError::KeyTaken)) => match prior(store, &r).await? {
            Prior::Answered(a) => Ok((a, true)),
            Prior::Created(res) => Ok((render(res, r).await?, true)),
            Prior::Nothing => Err(ServiceError::Conflict(
                "a request with this Idempotency-Key is in progress".into(),
            )),
        },
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_secret_opens_only_with_its_key() {
        let k = SealKey::new("pt_caller", "key-1");
        let secret = "pt_0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef";
        let s = seal(&k, secret);
        assert_ne!(s, secret);
        assert_eq!(unseal(&k, &s).as_deref(), Some(secret));
        let other = SealKey::new("pt_caller", "key-2");
        assert_ne!(unseal(&other, &s).as_deref(), Some(secret));
    }

    #[test]
    fn fingerprints_separate_parts() {
        assert_ne!(
            fingerprint("r", &[b"ab", b"c"]),
            fingerprint("r", &[b"a", b"bc"])
        );
        assert_eq!(fingerprint("r", &[b"ab"]), fingerprint("r", &[b"ab"]));
        assert!(check_key("").is_err());
        assert!(check_key("a b").is_err());
        assert!(check_key("550e8400-e29b-41d4-a716-446655440000").is_ok());
    }
}
