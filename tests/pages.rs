//! The dashboard's pages over HTTP, without a browser: each answers HTML with its heading,
//! a sweep's grid is a heat map with one cell per combination, and a page for something
//! that does not exist answers the API's status in an HTML error page.

use crate::common;

async fn page(url: &str) -> (u16, String) {
    let r = reqwest::get(url).await.unwrap();
    let status = r.status().as_u16();
    let ctype = r.headers()["content-type"].to_str().unwrap().to_string();
    assert!(ctype.starts_with("text/html"), "{url}: {ctype}");
    (status, r.text().await.unwrap())
}

#[tokio::test(flavor = "multi_thread")]
async fn a_sweep_is_a_heat_map_and_missing_things_are_404_pages() {
    let dir = tempfile::tempdir().unwrap();
    let s = common::start_server(&common::serve_config(dir.path())).await;
    let http = s.http.clone();
    let body = serde_json::json!({
        "request": {"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
                    "samples": 20, "max_iterations": 3, "seed": 1, "params": {"horizon": 1}},
        "grid": {"sigma_ini": [1.0, 10.0], "v": [0.1], "epsilon_ini": [0.1, 1.0], "alpha": [1e-7], "seeds": 1}
    });
    let queued = common::post_json(&format!("{http}/v1/trajectory-sweeps"), &body).await;
    assert_eq!(queued["status"], "queued");
    let id = queued["id"].as_str().unwrap().to_string();
    // The grid has the request's shape from the start, cells waiting or done.
    let (status, html) = page(&format!("{http}/trajectory-sweeps/{id}")).await;
    assert_eq!(status, 200, "{html}");
    assert_eq!(html.matches("<td").count(), 4, "{html}");
    common::job_reaches(&http, &id, "finished").await;
    // The grid alone, which the page's script fetches as combinations finish.
    let (status, fragment) = page(&format!("{http}/trajectory-sweeps/{id}/grid")).await;
    assert_eq!(status, 200);
    assert!(!fragment.contains("<h1>") && fragment.contains("4 of 4 combinations done"));
    assert_eq!(fragment.matches("data-cell").count(), 4, "{fragment}");
    let (status, html) = page(&format!("{http}/trajectory-sweeps/{id}")).await;
    assert_eq!(status, 200, "{html}");
    assert!(html.contains("<table class=\"heat\">"), "{html}");
    assert_eq!(
        html.matches("data-cell").count(),
        4,
        "one cell per combination"
    );
    assert_eq!(
        html.matches("<tr>").count(),
        3,
        "a header and one row per (sigma_ini, v)"
    );
    let (status, html) = page(&format!("{http}/jobs/{id}")).await;
    assert_eq!(status, 200);
    assert!(
        html.contains(&format!("/trajectory-sweeps/{id}")),
        "the job links its grid"
    );
    for path in ["/", "/image-sets", "/jobs", "/models", "/view-scorers"] {
        let (status, html) = page(&format!("{http}{path}")).await;
        assert_eq!(status, 200, "{path}");
        assert!(html.contains("<h1>"), "{path}");
    }
    for path in [
        "/jobs/none",
        "/image-sets/none",
        "/sorting-sessions/none",
        "/clusterings/none",
        "/trajectory-jobs/none",
        "/trajectory-sweeps/none",
        "/view-scorers/none",
    ] {
        let (status, html) = page(&format!("{http}{path}")).await;
        assert_eq!(status, 404, "{path}");
        assert!(html.contains("not found"), "{path}: {html}");
    }
    s.shutdown().await;
}
