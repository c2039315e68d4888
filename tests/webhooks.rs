//! Webhooks against the real binary and real HTTP receivers (issue 19): every
//! delivery signed, a receiver that fails and then recovers gets every event
//! acknowledged exactly once by idempotency key, and a receiver that is down
//! the whole time ends with every delivery dead, visible in the API and metrics,
//! and a subscription's outbox holds at most its cap of waiting deliveries.

use crate::common;
use crate::on_both_backends;

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Bytes;
use axum::http::{HeaderMap, StatusCode};
use common::{ADMIN, Backend, Server, TestDb, pointers};
use hmac::{Hmac, KeyInit, Mac};
use serde_json::{Value, json};
use sha2::Sha256;

/// What a receiver saw: per request, the idempotency key and the status it answered.
#[derive(Default)]
struct Seen {
    requests: Vec<(String, u16)>,
    bad_signatures: usize,
    bodies: BTreeMap<String, Value>,
}

/// A real HTTP receiver on port 0 that answers 500 to its first `fail_first`
/// requests, then 200, checking each signature with `secret` (set once known).
async fn receiver(fail_first: usize, secret: Arc<Mutex<String>>) -> (String, Arc<Mutex<Seen>>) {
    let seen = Arc::new(Mutex::new(Seen::default()));
    let state = seen.clone();
    let app = axum::Router::new().route(
        "/hook",
        axum::routing::post(move |headers: HeaderMap, body: Bytes| {
            let seen = state.clone();
            let secret = secret.clone();
            async move {
                let header = |name: &str| {
                    headers
                        .get(name)
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("")
                        .to_string()
                };
                let key = header("idempotency-key");
                let timestamp = header("x-lidarspace-timestamp");
                let signature = header("x-lidarspace-signature");
                let mut mac = Hmac::<Sha256>::new_from_slice(secret.lock().unwrap().as_bytes())
                    .expect("any key length");
                mac.update(format!("{timestamp}.").as_bytes());
                mac.update(&body);
                let hex: String = mac
                    .finalize()
                    .into_bytes()
                    .iter()
                    .map(|b| format!("{b:02x}"))
                    .collect();
                let mut seen = seen.lock().unwrap();
                if signature != format!("sha256={hex}") {
                    seen.bad_signatures += 1;
                }
                let status = if seen.requests.len() < fail_first {
                    500
                } else {
                    200
                };
                seen.requests.push((key.clone(), status));
                if let Ok(value) = serde_json::from_slice::<Value>(&body) {
                    seen.bodies.insert(key, value);
                }
                StatusCode::from_u16(status).expect("status")
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    (format!("http://{addr}/hook"), seen)
}

/// A URL on a port nobody listens on: a receiver down for the whole test.
fn down_url() -> String {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    format!("http://{}/hook", listener.local_addr().expect("addr"))
}

on_both_backends!(
    #[tokio::test]
    flaky_receivers_get_every_event_once_and_dead_ones_end_in_dead_letters
);
async fn flaky_receivers_get_every_event_once_and_dead_ones_end_in_dead_letters(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(
        &db,
        &["--webhook-backoff", "50ms", "--webhook-max-attempts", "6"],
    );
    let (room, scenario) = s.zoned_room().await;
    let hooks = format!("/api/v1/rooms/{room}/webhooks");

    let secret = Arc::new(Mutex::new(String::new()));
    let (flaky_url, flaky) = receiver(5, secret.clone()).await;
    let (status, created) = s.post(&hooks, Some(ADMIN), json!({"url": flaky_url})).await;
    assert_eq!(status, 201, "{created}");
    *secret.lock().unwrap() = created["secret"]
        .as_str()
        .expect("the secret, once")
        .to_string();
    let (status, dead) = s
        .post(&hooks, Some(ADMIN), json!({"url": down_url()}))
        .await;
    assert_eq!(status, 201, "{dead}");
    let dead_id = dead["id"].as_str().expect("id").to_string();
    for (body, pointer) in [
        (json!({"url": "ftp://x/y"}), "/url"),
        (json!({"url": "not a url"}), "/url"),
        (json!({"url": "http://x", "extra": 1}), ""),
    ] {
        let (status, problem) = s.post(&hooks, Some(ADMIN), body.clone()).await;
        assert_eq!(status, 422, "{body}: {problem}");
        if !pointer.is_empty() {
            assert_eq!(pointers(&problem), [pointer], "{problem}");
        }
    }
    let read = s.token("read", &room).await;
    let (status, _) = s.get(&hooks, Some(&read)).await;
    assert_eq!(status, 403, "subscriptions are the admin's");

    let (session, events) = s.play_closed(&room, scenario).await;
    let event_ids: Vec<String> = events
        .iter()
        .map(|e| e["id"].as_str().expect("id").to_string())
        .collect();

    // The flaky receiver: every event acknowledged exactly once, after retries.
    let mut done = false;
    for _ in 0..300 {
        let acked = flaky
            .lock()
            .unwrap()
            .requests
            .iter()
            .filter(|(_, status)| *status == 200)
            .count();
        let (_, list) = s.get(&hooks, Some(ADMIN)).await;
        let all_dead = list["webhooks"]
            .as_array()
            .expect("webhooks")
            .iter()
            .find(|w| w["id"] == dead_id.as_str())
            .is_some_and(|w| w["dead"].as_u64() == Some(events.len() as u64));
        if acked >= events.len() && all_dead {
            done = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(done, "deliveries did not finish");
    {
        let seen = flaky.lock().unwrap();
        assert_eq!(seen.bad_signatures, 0, "every delivery is signed");
        let mut acked: BTreeMap<&str, usize> = BTreeMap::new();
        for (key, status) in &seen.requests {
            if *status == 200 {
                *acked.entry(key.as_str()).or_default() += 1;
            }
        }
        let mut expected: Vec<&str> = event_ids.iter().map(String::as_str).collect();
        expected.sort_unstable();
        assert_eq!(acked.keys().copied().collect::<Vec<_>>(), expected);
        assert!(
            acked.values().all(|n| *n == 1),
            "each event acknowledged once"
        );
        assert_eq!(seen.requests.iter().filter(|(_, s)| *s == 500).count(), 5);
        let first = &events[0];
        let body = &seen.bodies[first["id"].as_str().expect("id")];
        assert_eq!(body["event"], *first);
        assert_eq!(body["room_id"], room.as_str());
        assert_eq!(body["session_id"], session.as_str());
    }

    // The dead receiver: every delivery dead after 6 attempts, in the API and the metrics.
    let (_, list) = s.get(&hooks, Some(ADMIN)).await;
    for hook in list["webhooks"].as_array().expect("webhooks") {
        assert!(
            hook.get("secret").is_none(),
            "the secret is shown once: {hook}"
        );
        assert_eq!(hook["pending"], 0, "{hook}");
    }
    let (status, dead_letters) = s
        .get(
            &format!("{hooks}/{dead_id}/deliveries?state=dead&limit=1000"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 200, "{dead_letters}");
    let dead_letters = dead_letters["deliveries"].as_array().expect("deliveries");
    assert_eq!(dead_letters.len(), events.len());
    for d in dead_letters {
        assert_eq!(d["attempts"], 6, "{d}");
        assert!(
            d["last_error"]
                .as_str()
                .unwrap_or("")
                .starts_with("not reached"),
            "{d}"
        );
    }
    assert_eq!(
        s.metric("lidarspace_webhook_dead_total").await,
        events.len() as f64
    );
    assert_eq!(
        s.metric("lidarspace_webhook_delivered_total").await,
        events.len() as f64
    );
    let (status, problem) = s
        .get(
            &format!("{hooks}/{dead_id}/deliveries?state=lost"),
            Some(ADMIN),
        )
        .await;
    assert_eq!(status, 422, "{problem}");

    // Deleting a subscription takes its outbox with it.
    let (status, _) = s
        .req(
            reqwest::Method::DELETE,
            &format!("{hooks}/{dead_id}"),
            Some(ADMIN),
            None,
        )
        .await;
    assert_eq!(status, 204);
    let (status, _) = s
        .get(&format!("{hooks}/{dead_id}/deliveries"), Some(ADMIN))
        .await;
    assert_eq!(status, 404);
}

on_both_backends!(
    #[tokio::test]
    a_subscriptions_outbox_holds_at_most_its_cap_of_waiting_deliveries
);
async fn a_subscriptions_outbox_holds_at_most_its_cap_of_waiting_deliveries(backend: Backend) {
    let db = TestDb::new(backend);
    let s = Server::start_on(
        &db,
        &[
            "--webhook-max-pending",
            "3",
            "--webhook-backoff",
            "1h",
            "--webhook-prune-interval",
            "100ms",
        ],
    );
    let (room, scenario) = s.zoned_room().await;
    let hooks = format!("/api/v1/rooms/{room}/webhooks");
    let (status, hook) = s
        .post(&hooks, Some(ADMIN), json!({"url": down_url()}))
        .await;
    assert_eq!(status, 201, "{hook}");
    let hook_id = hook["id"].as_str().expect("id").to_string();
    let (_, events) = s.play_closed(&room, scenario).await;

    // Every event got its first attempt or was dropped; 3 wait for a retry an hour away.
    let overflowed = events.len() - 3;
    let mut list = Value::Null;
    for _ in 0..100 {
        list = s.get(&hooks, Some(ADMIN)).await.1;
        let hook = &list["webhooks"][0];
        if hook["dead"].as_u64() == Some(overflowed as u64) && hook["pending"] == 3 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let listed = &list["webhooks"][0];
    assert_eq!(listed["pending"], 3, "{list}");
    assert_eq!(listed["dead"].as_u64(), Some(overflowed as u64), "{list}");
    let (_, dead) = s
        .get(
            &format!("{hooks}/{hook_id}/deliveries?state=dead&limit=1000"),
            Some(ADMIN),
        )
        .await;
    for d in dead["deliveries"].as_array().expect("deliveries") {
        assert_eq!(d["last_error"], "outbox full: dropped unsent", "{d}");
    }
    // The newest events are the ones kept waiting (ids begin with the stamp in ms).
    let stamp_ms = |d: &Value| -> u64 {
        let id = d["event_id"].as_str().expect("id");
        id.split('-')
            .next()
            .and_then(|ms| ms.parse().ok())
            .expect("stamp")
    };
    let (_, pending) = s
        .get(
            &format!("{hooks}/{hook_id}/deliveries?state=pending"),
            Some(ADMIN),
        )
        .await;
    let pending = pending["deliveries"].as_array().expect("deliveries");
    let dropped = dead["deliveries"].as_array().expect("deliveries");
    let oldest_waiting = pending.iter().map(stamp_ms).min().expect("3 waiting");
    let newest_dropped = dropped.iter().map(stamp_ms).max().expect("dropped ones");
    assert!(oldest_waiting >= newest_dropped, "{pending:?} {dropped:?}");
    // The gauges follow at the next prune pass.
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(s.metric("lidarspace_webhook_pending").await, 3.0);
    assert_eq!(
        s.metric("lidarspace_webhook_overflowed_total").await,
        overflowed as f64
    );
    assert_eq!(
        s.metric("lidarspace_webhook_outbox_rows").await,
        events.len() as f64
    );
}
