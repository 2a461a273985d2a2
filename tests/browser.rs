//! The dashboard in a real browser: Debian's Chromium driven over WebDriver (chromedriver)
//! against a server holding the tool pictures of `../shared/datasets/tools/conditions1`
//! sorted into 7 bins and a running trajectory job. It asserts on what a person sees: the
//! bins and their medoid pictures, no broken picture, no console error, a job's progress
//! moving on screen without a reload, the cancel button cancelling; and it saves
//! screenshots (light and dark, 1280 and 390 px wide) under `target/screenshots/`.
//!
//! The WebDriver calls are a few JSON requests over reqwest (already a dependency) rather
//! than a client crate: the test needs six endpoints of the W3C protocol.

use crate::common;

use std::time::{Duration, Instant};

use serde_json::{Value, json};

struct Driver {
    base: String,
    session: String,
    http: reqwest::Client,
    child: std::process::Child,
}

impl Driver {
    async fn start(dark: bool, width: u32, height: u32) -> Driver {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = std::process::Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let base = format!("http://127.0.0.1:{port}");
        let http = reqwest::Client::new();
        let deadline = Instant::now() + Duration::from_secs(20);
        while http.get(format!("{base}/status")).send().await.is_err() {
            assert!(Instant::now() < deadline, "chromedriver did not answer");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let mut args = vec![
            "--headless=new".to_string(),
            "--no-sandbox".into(),
            "--disable-gpu".into(),
            "--hide-scrollbars".into(),
            format!("--window-size={width},{height}"),
        ];
        if dark {
            args.push("--blink-settings=preferredColorScheme=0".into());
            args.push("--force-dark-mode".into());
        }
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": "/usr/bin/chromium", "args": args},
            "goog:loggingPrefs": {"browser": "ALL"}
        }}});
        let r: Value = http
            .post(format!("{base}/session"))
            .json(&caps)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let session = r["value"]["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no WebDriver session: {r}"))
            .to_string();
        Driver {
            base,
            session,
            http,
            child,
        }
    }

    async fn cmd(&self, method: reqwest::Method, path: &str, body: Value) -> Value {
        let url = format!("{}/session/{}{path}", self.base, self.session);
        let request = self.http.request(method.clone(), &url);
        let request = if method == reqwest::Method::GET {
            request
        } else {
            request.json(&body)
        };
        let r = request.send().await.unwrap();
        let v: Value = r.json().await.unwrap();
        assert!(
            v["value"].get("error").is_none(),
            "WebDriver {path}: {}",
            v["value"]
        );
        v["value"].clone()
    }

    async fn go(&self, url: &str) {
        self.cmd(reqwest::Method::POST, "/url", json!({"url": url}))
            .await;
    }

    /// Runs `script` (a function body) in the page and returns its value.
    async fn js(&self, script: &str) -> Value {
        self.cmd(
            reqwest::Method::POST,
            "/execute/sync",
            json!({"script": script, "args": []}),
        )
        .await
    }

    /// The browser console's errors since the last call (chromedriver's log endpoint).
    async fn console_errors(&self) -> Vec<String> {
        let v = self
            .cmd(reqwest::Method::POST, "/se/log", json!({"type": "browser"}))
            .await;
        v.as_array()
            .into_iter()
            .flatten()
            .filter(|e| e["level"] == "SEVERE")
            .map(|e| e["message"].as_str().unwrap_or("").to_string())
            .collect()
    }

    /// Presses and releases a key (a WebDriver key code, e.g. `\u{E004}` for Tab).
    async fn key(&self, key: char) {
        let actions = json!({"actions": [{"type": "key", "id": "keyboard", "actions": [
            {"type": "keyDown", "value": key.to_string()},
            {"type": "keyUp", "value": key.to_string()}
        ]}]});
        self.cmd(reqwest::Method::POST, "/actions", actions).await;
    }

    async fn screenshot(&self, name: &str) {
        use base64::Engine;
        let v = self
            .cmd(reqwest::Method::GET, "/screenshot", Value::Null)
            .await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(v.as_str().unwrap())
            .unwrap();
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/screenshots");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("{name}.png")), png).unwrap();
    }

    /// Ends the session, which closes Chromium, and stops chromedriver (see the `Drop`).
    fn quit(self) {
        drop(self);
    }
}

/// The session is ended in `Drop`, not only by [`Driver::quit`], so that a test that panics
/// midway does not leave headless Chromium running: killing chromedriver alone orphans the
/// browser it started. `Drop` cannot await, so the W3C `DELETE /session/{id}` goes over a
/// plain blocking socket. Checked by hand with a test that panicked after opening a page: 11
/// Chromium processes before, none left 3 s after the drop (52 ms).
impl Drop for Driver {
    fn drop(&mut self) {
        use std::io::{Read, Write};
        let host = self.base.trim_start_matches("http://");
        if let Ok(mut socket) = std::net::TcpStream::connect(host) {
            let _ = socket.set_read_timeout(Some(Duration::from_secs(20)));
            let request = format!(
                "DELETE /session/{} HTTP/1.1\r\nHost: {host}\r\nContent-Length: 0\r\n\
                 Connection: close\r\n\r\n",
                self.session
            );
            if socket.write_all(request.as_bytes()).is_ok() {
                // chromedriver answers once the browser has gone, and keeps the connection
                // open whatever the request says: read up to the end of the answer's body.
                let mut answer = Vec::new();
                let mut chunk = [0u8; 4096];
                while let Ok(n @ 1..) = socket.read(&mut chunk) {
                    answer.extend_from_slice(&chunk[..n]);
                    if answered(&answer) {
                        break;
                    }
                }
            }
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Whether `answer` holds a whole HTTP answer: its head and `Content-Length` bytes of body.
fn answered(answer: &[u8]) -> bool {
    let text = String::from_utf8_lossy(answer);
    let Some((head, body)) = text.split_once("\r\n\r\n") else {
        return false;
    };
    let length = head
        .lines()
        .filter_map(|line| line.split_once(':'))
        .find(|(name, _)| name.eq_ignore_ascii_case("content-length"))
        .and_then(|(_, value)| value.trim().parse::<usize>().ok());
    length.is_none_or(|length| body.len() >= length)
}

/// Waits until `script` returns true in the page. The deadline is generous because the page
/// waits on jobs that run at a low priority (nice 10) beside the rest of the suite: on a slow
/// day of a 2-core machine the sweep's first cell took over 30 s under the suite's load.
async fn until(d: &Driver, script: &str, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while d.js(script).await != json!(true) {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// How many elements of the page match `selector`.
async fn count(d: &Driver, selector: &str) -> Value {
    d.js(&format!(
        "return document.querySelectorAll('{selector}').length;"
    ))
    .await
}

/// Marks the page, so that [`assert_same_page`] can tell it was not reloaded since.
async fn mark_page(d: &Driver) {
    d.js("window.__same_page = 'yes'; return 0;").await;
}

async fn assert_same_page(d: &Driver) {
    let same = d.js("return window.__same_page;").await;
    assert_eq!(same, json!("yes"), "the page was reloaded");
}

/// Every picture on the page has loaded (lazy ones are scrolled into view first).
const ALL_PICTURES_LOADED: &str = "window.scrollTo(0, document.body.scrollHeight);\
    const imgs = Array.from(document.images);\
    return imgs.length > 0 && imgs.every(i => i.complete && i.naturalWidth > 0);";

/// Every picture has alternative text.
const ALL_ALT: &str = "return Array.from(document.images).every(i => i.alt.trim().length > 0);";

fn tools_available() -> Option<std::path::PathBuf> {
    let why = "chromium and chromium-driver are not installed (make browser-deps)";
    if !common::tool("chromium", &["--version"], why)
        || !common::tool("chromedriver", &["--version"], why)
    {
        return None;
    }
    common::provisioned_models()?;
    common::shared_dataset("tools/conditions1")
}

#[tokio::test(flavor = "multi_thread")]
async fn a_person_sees_the_bins_watches_a_job_and_cancels_it() {
    let Some(pictures) = tools_available() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::serve_config(dir.path());
    config.max_body_bytes = 64 << 20;
    let s = common::start_server(&config).await;
    let http = s.http.clone();

    // The pictures, uploaded as a person would from a terminal.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"))
        .args([
            "image-sets",
            "upload",
            "--label-from-dir",
            "--object-from-name",
            "1",
        ])
        .args(["--name", "tools, condition 1", "--json", "--server", &http])
        .arg(&pictures)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let set: Value = serde_json::from_slice(&out.stdout).unwrap();
    let set_id = set["id"].as_str().unwrap().to_string();
    let session: Value = common::post_json(
        &format!("{http}/v1/sorting-sessions"),
        &json!({"image_set_id": set_id, "bins": 7, "seed": 1}),
    )
    .await;
    let session_id = session["id"]
        .as_str()
        .unwrap_or_else(|| panic!("{session}"));
    let clustering: Value = common::post_json(
        &format!("{http}/v1/clusterings"),
        &json!({"image_set_id": set_id, "algorithm": "agglomerative", "k": 7,
                      "features": {"model": "efficientnet-lite0"}}),
    )
    .await;
    assert!(clustering["id"].is_string(), "{clustering}");
    // A trajectory job long enough to be watched and cancelled.
    let job: Value = common::post_json(
        &format!("{http}/v1/trajectory-jobs"),
        &json!({"robot": "iiwa14", "task": {"kind": "positioning", "target_mm": [500, 500, 500]},
                      "samples": 2000, "max_iterations": 1000, "seed": 3,
                      "params": {"tolerance_mm": 1e-9, "horizon": 10}}),
    )
    .await;
    let job_id = job["id"].as_str().unwrap().to_string();

    let d = Driver::start(false, 1280, 1000).await;

    // The sorting session: 7 bins, each with its medoid picture; every picture loads.
    d.go(&format!("{http}/sorting-sessions/{session_id}")).await;
    let bins = count(&d, "section.bin").await;
    assert_eq!(bins, json!(7));
    let medoids = count(&d, "section.bin figure.medoid img").await;
    assert_eq!(medoids, json!(7));
    let objects = count(&d, "li.object").await;
    assert_eq!(objects, json!(28));
    let flagged = count(&d, "li.object.ambiguous").await;
    let expected = session["objects"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o["ambiguous"] == true)
        .count();
    assert_eq!(
        flagged,
        json!(expected),
        "every doubtful object is flagged on the page"
    );
    d.screenshot("session-light-1280").await;
    until(&d, ALL_PICTURES_LOADED, "the session's pictures").await;
    assert_eq!(d.js(ALL_ALT).await, json!(true));
    assert_eq!(d.console_errors().await, Vec::<String>::new());

    // The keyboard reaches everything: the first Tab lands on the skip link, which moves
    // past the navigation; Tab then walks the navigation's links in order.
    const TAB: char = '\u{E004}';
    const ENTER: char = '\u{E007}';
    let focused = "return document.activeElement.textContent.trim();";
    d.key(TAB).await;
    assert_eq!(d.js(focused).await, json!("Skip to content"));
    d.key(ENTER).await;
    assert_eq!(d.js("return window.location.hash;").await, json!("#main"));
    d.go(&format!("{http}/sorting-sessions/{session_id}")).await;
    let mut order = vec![];
    for _ in 0..8 {
        d.key(TAB).await;
        order.push(d.js(focused).await.as_str().unwrap_or("").to_string());
    }
    assert_eq!(
        order,
        [
            "Skip to content",
            "ursa",
            "Overview",
            "Image sets",
            "Jobs",
            "Views",
            "Models",
            "API"
        ]
    );

    // The clustering: the confusion matrix against the 7 labels, the 112 pictures by
    // cluster, every picture loaded.
    d.go(&format!(
        "{http}/clusterings/{}",
        clustering["id"].as_str().unwrap()
    ))
    .await;
    let rows = count(&d, "table.confusion tbody tr").await;
    assert_eq!(rows, json!(7));
    let columns = count(&d, "table.confusion thead th").await;
    assert_eq!(columns, json!(9), "cluster, the 7 labels, total");
    let shown = count(&d, "section.cluster img").await;
    assert_eq!(shown, json!(112));
    until(&d, ALL_PICTURES_LOADED, "the clustering's pictures").await;
    assert_eq!(d.js(ALL_ALT).await, json!(true));
    assert_eq!(d.console_errors().await, Vec::<String>::new());

    // The contact sheet pages its pictures.
    d.go(&format!("{http}/image-sets/{set_id}")).await;
    let shown = count(&d, "ul.sheet img").await;
    assert_eq!(
        shown,
        json!(60),
        "the first page holds 60 of the 112 pictures"
    );
    until(&d, ALL_PICTURES_LOADED, "the contact sheet").await;
    assert_eq!(d.js(ALL_ALT).await, json!(true));
    d.js("window.scrollTo(0, 0); return 0;").await;
    d.screenshot("image-set-light-1280").await;
    // The DMVC choices show only once the dmvc method is picked.
    let deep_hidden = "return document.querySelector('#sort-deep').hidden;";
    assert_eq!(d.js(deep_hidden).await, json!(true));
    d.js(
        "const m = document.querySelector('#sort-method'); m.value = 'dmvc'; \
          m.dispatchEvent(new Event('change')); return 0;",
    )
    .await;
    assert_eq!(d.js(deep_hidden).await, json!(false));
    d.screenshot("image-set-dmvc-light-1280").await;
    assert_eq!(d.console_errors().await, Vec::<String>::new());

    // The running job: its progress changes on screen without a reload.
    d.go(&format!("{http}/jobs/{job_id}")).await;
    mark_page(&d).await;
    until(
        &d,
        "return document.querySelector('[data-status-of] .badge, .badge').textContent.length > 0;",
        "the job page",
    )
    .await;
    let first = d
        .js("return document.querySelector('.progress .pct').textContent;")
        .await;
    until(
        &d,
        &format!(
            "return document.querySelector('.progress .pct').textContent !== {first} \
             && document.querySelectorAll('ol.events li').length > 0;"
        ),
        "the progress to move",
    )
    .await;
    assert_same_page(&d).await;
    d.screenshot("job-running-light-1280").await;

    // Its learning curve grows on screen without a reload.
    d.go(&format!("{http}/trajectory-jobs/{job_id}")).await;
    mark_page(&d).await;
    let points = "return document.querySelector('[data-curves] polyline').getAttribute('points').split(' ').length;";
    let before = d.js(points).await.as_u64().unwrap();
    until(
        &d,
        &format!("{} > {before};", points.trim_end_matches(';')),
        "the learning curve to grow",
    )
    .await;
    assert_same_page(&d).await;
    d.screenshot("trajectory-running-light-1280").await;
    assert_eq!(d.console_errors().await, Vec::<String>::new());

    // The cancel button cancels it.
    d.go(&format!("{http}/jobs/{job_id}")).await;
    d.js("document.querySelector('[data-cancel]').click(); return 0;")
        .await;
    common::job_reaches(&http, &job_id, "cancelled").await;
    until(
        &d,
        "return document.body.textContent.includes('cancelled');",
        "the page to show the cancellation",
    )
    .await;
    assert_eq!(d.console_errors().await, Vec::<String>::new());

    // A sweep's grid (thesis Table 7.1) fills in on screen without a reload.
    let sweep: Value = common::post_json(
        &format!("{http}/v1/trajectory-sweeps"),
        // Runs that never meet their tolerance, so that the sweep is still running when it
        // is cancelled (with the default 16 iterations it ended in 1.5 s on a fast machine,
        // before the click; here a cell takes about 4 s, the sweep about 30 s).
        &json!({"request": {"robot": "irb140", "task": {"kind": "positioning", "target_mm": [400, 100, 300]}, "seed": 11,
                            "max_iterations": 300, "params": {"tolerance_mm": 1e-9}},
                "grid": {"sigma_ini": [1, 2, 3, 5], "v": [0.05, 0.1], "epsilon_ini": [1000], "alpha": [1e-7], "seeds": 100}}),
    )
    .await;
    let sweep_id = sweep["id"].as_str().unwrap().to_string();
    d.go(&format!("{http}/trajectory-sweeps/{sweep_id}")).await;
    mark_page(&d).await;
    let filled = "document.querySelectorAll('[data-sweep-grid] td[data-cell]').length";
    let before = d.js(&format!("return {filled};")).await.as_u64().unwrap();
    assert_eq!(
        count(&d, "[data-sweep-grid] td").await,
        json!(8),
        "the grid's shape at once"
    );
    until(
        &d,
        &format!("return {filled} > {before};"),
        "the sweep's grid to fill in",
    )
    .await;
    assert_same_page(&d).await;
    d.screenshot("sweep-running-light-1280").await;
    assert_eq!(d.console_errors().await, Vec::<String>::new());
    d.js("document.querySelector('[data-cancel]').click(); return 0;")
        .await;
    common::job_reaches(&http, &sweep_id, "cancelled").await;

    // Overview and models render without errors.
    for page in ["/", "/jobs", "/image-sets", "/models"] {
        d.go(&format!("{http}{page}")).await;
        assert_eq!(
            d.js("return document.querySelector('h1') !== null;").await,
            json!(true)
        );
        assert_eq!(d.console_errors().await, Vec::<String>::new(), "{page}");
    }
    d.go(&format!("{http}/")).await;
    d.screenshot("overview-light-1280").await;

    // The upload form, as a person fills it (the files put into its input, since a headless
    // browser has no file dialog; such files carry no folder). A label from folders is
    // refused next to its field; object ids read from the names by the server.
    d.go(&format!("{http}/image-sets")).await;
    d.js(r##"
        const png = (v) => {
          const c = document.createElement("canvas"); c.width = 8; c.height = 8;
          const g = c.getContext("2d"); g.fillStyle = `rgb(${v}, 90, 30)`; g.fillRect(0, 0, 8, 8);
          const b = atob(c.toDataURL("image/png").split(",")[1]);
          return Uint8Array.from(b, (ch) => ch.charCodeAt(0));
        };
        const dt = new DataTransfer();
        ["11.png", "12.png", "21.png"].forEach((n, i) =>
          dt.items.add(new File([png(40 * i)], n, { type: "image/png" })));
        document.querySelector("#upload-files").files = dt.files;
        document.querySelector("#upload-name").value = "from the browser";
        document.querySelector("#upload-object").value = "1";
        document.querySelector("#upload-label").checked = true;
        document.querySelector("[data-upload]").requestSubmit();
        return 0;"##)
        .await;
    until(
        &d,
        "return document.querySelector('[data-error-of=\"label_from_dir\"]').textContent.includes('folder');",
        "the label rule's error beside its field",
    )
    .await;
    // The refused request is the only thing the console reports.
    let refused = d.console_errors().await;
    assert!(refused.iter().all(|e| e.contains("400")), "{refused:?}");
    d.js("document.querySelector('#upload-label').checked = false; \
          document.querySelector('[data-upload]').requestSubmit(); return 0;")
        .await;
    until(
        &d,
        "return /^\\/image-sets\\/[^/]+$/.test(location.pathname);",
        "the new set's page",
    )
    .await;
    let path = d.js("return location.pathname;").await;
    let id = path.as_str().unwrap().rsplit('/').next().unwrap();
    let uploaded = common::get_json(&format!("{http}/v1/image-sets/{id}")).await;
    let objects: Vec<&str> = uploaded["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|im| im["object_id"].as_str().unwrap_or("none"))
        .collect();
    assert_eq!(objects, ["1", "1", "2"], "{uploaded}");
    assert_eq!(d.console_errors().await, Vec::<String>::new());
    d.quit();

    // Dark mode at a phone's width: the bins stack and nothing overflows sideways.
    let d = Driver::start(true, 390, 900).await;
    d.go(&format!("{http}/sorting-sessions/{session_id}")).await;
    let overflow = d
        .js("return document.documentElement.scrollWidth <= window.innerWidth;")
        .await;
    assert_eq!(overflow, json!(true), "the page is wider than a phone");
    d.screenshot("session-dark-390").await;
    d.quit();
    s.shutdown().await;
}
