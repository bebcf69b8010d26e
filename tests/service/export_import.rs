//! Export and import through the API: a map saved on one server and loaded on another is the
//! same map and keeps evolving the same way; a malformed document is refused with a clear code.

use super::durability::*;
use crate::support;
use slamd::server::Storage;
use support::*;

/// A map saved on one server and loaded on another is the same map, and keeps evolving the
/// same way; a malformed document is refused with a clear code.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn export_and_import_round_trip_bit_for_bit() {
    let dir = TempDir::new("export");
    let a = start(Storage::Memory).await;
    let b = start(storage(&dir, 4)).await;
    for k in 0..3 {
        let input = batches(k, 21, 20, 3);
        let src = a
            .client
            .create_session(&config(k))
            .await
            .expect("create")
            .id;
        post_all(&a.client, &src, &input[..12]).await;
        let doc = export(&a.client, &src).await;
        assert_eq!(doc["format"], "slamd-session");
        assert_eq!(doc["format_version"], 1);
        let copy = import(&b.client, &doc).await.expect("import").id;
        assert_ne!(copy, src);
        let what = format!("kind {k} imported");
        assert_same_view(
            &view(&a.client, &src).await,
            &view(&b.client, &copy).await,
            &what,
        );
        let (sa, sb) = (
            a.client.get_session(&src).await.expect("info"),
            b.client.get_session(&copy).await.expect("info"),
        );
        assert_eq!(sa.config, sb.config, "{what}: settings");
        assert_eq!(sa.stats.batches, sb.stats.batches);
        // Both go on identically, and the copy survives a restart of its server.
        post_all(&a.client, &src, &input[12..]).await;
        post_all(&b.client, &copy, &input[12..]).await;
        let what = format!("kind {k} after more batches");
        assert_same_view(
            &view(&a.client, &src).await,
            &view(&b.client, &copy).await,
            &what,
        );
    }
    let ids: Vec<String> = b
        .client
        .list_sessions()
        .await
        .expect("list")
        .sessions
        .into_iter()
        .map(|s| s.id)
        .collect();
    let before: Vec<_> =
        futures_util::future::join_all(ids.iter().map(|id| view(&b.client, id))).await;
    b.crash().await;
    let b = start(storage(&dir, 4)).await;
    for (id, v) in ids.iter().zip(&before) {
        assert_same_view(
            v,
            &view(&b.client, id).await,
            "imported session after a crash",
        );
    }
    // Refusals.
    let src = a.client.list_sessions().await.expect("list").sessions[0]
        .id
        .clone();
    let good = export(&a.client, &src).await;
    let mut v2 = good.clone();
    v2["format_version"] = 2.into();
    let e = import(&b.client, &v2).await.expect_err("future version");
    assert_eq!(
        (e.status(), code(&e)),
        (Some(422), "unsupported_export_version")
    );
    let mut short = good.clone();
    short["state"]["filter"]["mean"]
        .as_array_mut()
        .expect("mean")
        .pop();
    let e = import(&b.client, &short).await.expect_err("wrong shape");
    assert_eq!(code(&e), "invalid_import");
    let mut negative = good.clone();
    negative["state"]["filter"]["covariance_lower"][0] = (-1.0).into();
    let e = import(&b.client, &negative)
        .await
        .expect_err("negative variance");
    assert_eq!(code(&e), "invalid_import");
    let mut dup = good;
    let lms = dup["state"]["filter"]["landmarks"]
        .as_array_mut()
        .expect("landmarks");
    let first = lms[0]["id"].clone();
    lms[1]["id"] = first;
    let e = import(&b.client, &dup).await.expect_err("duplicate names");
    assert_eq!(code(&e), "invalid_import");
    let e = import(&b.client, &serde_json::json!({"format": "x"}))
        .await
        .expect_err("garbage");
    assert_eq!(e.status(), Some(422));
    a.stop().await;
    b.stop().await;
}
