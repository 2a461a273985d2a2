//! Authentication on both faces: a server with tokens answers 401 / UNAUTHENTICATED without
//! a valid one and 403 / PERMISSION_DENIED with too small a scope (naming the scope needed),
//! for each route class (read, write, delete, tokens); the dashboard's login sets an
//! `HttpOnly`, `SameSite=Strict` cookie whose writes need the CSRF token; the database keeps
//! no clear token; and a server off loopback with no token refuses to start.

use crate::common;

use reqwest::StatusCode;
use serde_json::json;
use tonic::Code;
use ursa::grpc::pb::dataset_service_client::DatasetServiceClient;
use ursa::grpc::pb::job_service_client::JobServiceClient;
use ursa::grpc::pb::{CreateDatasetRequest, DeleteDatasetRequest, ListJobsRequest};
use ursa::model::Scope;
use ursa::service::auth::{NewTokenRequest, csrf_token};

/// A core over the server's own data dir: tokens made the way `ursa tokens create` makes
/// them, while the server runs.
async fn token(dir: &std::path::Path, scope: Scope) -> String {
    let store = std::sync::Arc::new(
        ursa::store::sqlite::SqliteStore::open(&dir.join("ursa.db"))
            .await
            .unwrap(),
    );
    let blobs = std::sync::Arc::new(ursa::store::blobs::DiskBlobStore::new(dir.join("blobs")));
    let ursa = ursa::service::Ursa::new(store, blobs, Default::default());
    let made = ursa
        .create_token(NewTokenRequest {
            name: format!("{}-holder", scope.as_str()),
            scope,
        })
        .await
        .unwrap();
    assert!(made.token.starts_with("ursa_"));
    made.token
}

async fn send(
    method: reqwest::Method,
    url: &str,
    token: Option<&str>,
    body: Option<serde_json::Value>,
) -> (StatusCode, serde_json::Value) {
    let client = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let mut r = client.request(method, url);
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    if let Some(b) = body {
        r = r.json(&b);
    }
    let r = r.send().await.unwrap();
    let status = r.status();
    let v = r.json().await.unwrap_or(serde_json::Value::Null);
    (status, v)
}

fn with_token<T>(message: T, token: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    if let Some(t) = token {
        r.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    r
}

#[tokio::test(flavor = "multi_thread")]
async fn tokens_open_what_their_scope_allows_on_both_faces() {
    let dir = tempfile::tempdir().unwrap();
    let s = common::start_server(&common::serve_config(dir.path())).await;
    let http = s.http.clone();
    let dataset = json!({"features": [[0.0, 1.0], [2.0, 3.0]]});

    // No token exists: on loopback everything is open.
    let (status, _) = send(reqwest::Method::GET, &format!("{http}/v1/jobs"), None, None).await;
    assert_eq!(status, StatusCode::OK);

    let read = token(dir.path(), Scope::Read).await;
    let write = token(dir.path(), Scope::Write).await;
    let admin = token(dir.path(), Scope::Admin).await;

    // HTTP. Without a token (or with a wrong one): 401, saying how to send one.
    for bad in [None, Some("ursa_nothere_00"), Some("not-a-token")] {
        let (status, body) =
            send(reqwest::Method::GET, &format!("{http}/v1/jobs"), bad, None).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED, "{bad:?}: {body}");
        assert_eq!(body["error"]["code"], "unauthenticated");
    }
    let r = reqwest::get(format!("{http}/v1/image-sets")).await.unwrap();
    assert_eq!(r.headers()["www-authenticate"], "Bearer realm=\"ursa\"");
    // The secret part must match, not only the id.
    let forged = format!("{}ff", &read[..read.len() - 2]);
    let forged = if forged == read {
        format!("{}00", &read[..read.len() - 2])
    } else {
        forged
    };
    let (status, _) = send(
        reqwest::Method::GET,
        &format!("{http}/v1/jobs"),
        Some(&forged),
        None,
    )
    .await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    // Open routes stay open.
    for path in [
        "/healthz",
        "/readyz",
        "/openapi.json",
        "/assets/ursa.css",
        "/login",
    ] {
        let r = reqwest::get(format!("{http}{path}")).await.unwrap();
        assert_eq!(r.status(), StatusCode::OK, "{path}");
    }
    // Read: lists, not writes.
    let (status, _) = send(
        reqwest::Method::GET,
        &format!("{http}/v1/jobs"),
        Some(&read),
        None,
    )
    .await;
    assert_eq!(status, StatusCode::OK);
    let (status, body) = send(
        reqwest::Method::POST,
        &format!("{http}/v1/datasets"),
        Some(&read),
        Some(dataset.clone()),
    )
    .await;
    assert_eq!(status, StatusCode::FORBIDDEN, "{body}");
    assert_eq!(body["error"]["code"], "permission_denied");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("needs scope write"),
        "{body}"
    );
    // Write: creates, not deletes.
    let (status, created) = send(
        reqwest::Method::POST,
        &format!("{http}/v1/datasets"),
        Some(&write),
        Some(dataset.clone()),
    )
    .await;
    assert_eq!(status, StatusCode::CREATED, "{created}");
    let id = created["id"].as_str().unwrap();
    let url = format!("{http}/v1/datasets/{id}");
    let (status, body) = send(reqwest::Method::DELETE, &url, Some(&write), None).await;
    assert_eq!(status, StatusCode::FORBIDDEN);
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("needs scope admin")
    );
    let (status, body) = send(
        reqwest::Method::GET,
        &format!("{http}/v1/tokens"),
        Some(&write),
        None,
    )
    .await;
    assert_eq!(status, StatusCode::FORBIDDEN, "{body}");
    // Admin: deletes, and manages tokens; a revoked token opens nothing.
    let (status, _) = send(reqwest::Method::DELETE, &url, Some(&admin), None).await;
    assert_eq!(status, StatusCode::NO_CONTENT);
    let (status, listed) = send(
        reqwest::Method::GET,
        &format!("{http}/v1/tokens"),
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(listed["tokens"].as_array().unwrap().len(), 3);
    assert!(
        !listed.to_string().contains(&read[20..]),
        "no secret is listed"
    );
    let (status, made) = send(
        reqwest::Method::POST,
        &format!("{http}/v1/tokens"),
        Some(&admin),
        Some(json!({"name": "short-lived", "scope": "read"})),
    )
    .await;
    assert_eq!(status, StatusCode::CREATED, "{made}");
    let short = made["token"].as_str().unwrap().to_string();
    let (status, _) = send(
        reqwest::Method::GET,
        &format!("{http}/v1/jobs"),
        Some(&short),
        None,
    )
    .await;
    assert_eq!(status, StatusCode::OK);
    let (status, _) = send(
        reqwest::Method::DELETE,
        &format!("{http}/v1/tokens/{}", made["id"].as_str().unwrap()),
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(status, StatusCode::NO_CONTENT);
    let (status, _) = send(
        reqwest::Method::GET,
        &format!("{http}/v1/jobs"),
        Some(&short),
        None,
    )
    .await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);

    // gRPC: the same classes, the same check.
    let mut jobs = JobServiceClient::connect(s.grpc.clone()).await.unwrap();
    let mut datasets = DatasetServiceClient::connect(s.grpc.clone()).await.unwrap();
    let e = jobs
        .list_jobs(with_token(ListJobsRequest::default(), None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");
    let e = jobs
        .list_jobs(with_token(
            ListJobsRequest::default(),
            Some("ursa_nothere_00"),
        ))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    jobs.list_jobs(with_token(ListJobsRequest::default(), Some(&read)))
        .await
        .unwrap();
    let csv = CreateDatasetRequest {
        name: "csv".into(),
        csv: b"x,y\n0,0\n1,1\n".to_vec(),
        ..Default::default()
    };
    let e = datasets
        .create_dataset(with_token(csv.clone(), Some(&read)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(e.message().contains("needs scope write"), "{}", e.message());
    let ds = datasets
        .create_dataset(with_token(csv, Some(&write)))
        .await
        .unwrap()
        .into_inner();
    let delete = DeleteDatasetRequest { id: ds.id.clone() };
    let e = datasets
        .delete_dataset(with_token(delete.clone(), Some(&write)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied);
    assert!(e.message().contains("needs scope admin"));
    datasets
        .delete_dataset(with_token(delete, Some(&admin)))
        .await
        .unwrap();
    // Health stays open.
    let channel = tonic::transport::Channel::from_shared(s.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    health
        .check(tonic_health::pb::HealthCheckRequest::default())
        .await
        .unwrap();

    // The database holds hashes, never the tokens or their secrets.
    s.shutdown().await;
    for entry in std::fs::read_dir(dir.path()).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() {
            let bytes = std::fs::read(&path).unwrap();
            for t in [&read, &write, &admin] {
                let secret = t.rsplit('_').next().unwrap();
                assert!(
                    !bytes.windows(secret.len()).any(|w| w == secret.as_bytes()),
                    "{} holds a token's secret",
                    path.display()
                );
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_dashboard_logs_in_with_a_cookie_and_its_writes_need_the_csrf_token() {
    let dir = tempfile::tempdir().unwrap();
    let s = common::start_server(&common::serve_config(dir.path())).await;
    let http = s.http.clone();
    let write = token(dir.path(), Scope::Write).await;
    let client = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();

    // A page without a session goes to the login form, which comes back to it.
    let r = client
        .get(format!("{http}/jobs?page=2"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::SEE_OTHER);
    assert_eq!(r.headers()["location"], "/login?next=%2Fjobs%3Fpage%3D2");
    // A wrong token: the form again, the message beside the field.
    let r = client
        .post(format!("{http}/login"))
        .form(&[("token", "ursa_nope_00"), ("next", "/jobs")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
    assert!(r.text().await.unwrap().contains("not valid"));
    // The right one: two cookies, then the page.
    let r = client
        .post(format!("{http}/login"))
        .form(&[("token", write.as_str()), ("next", "//elsewhere.example")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::SEE_OTHER);
    assert_eq!(r.headers()["location"], "/", "never sent off the site");
    let cookies: Vec<String> = r
        .headers()
        .get_all("set-cookie")
        .iter()
        .map(|v| v.to_str().unwrap().to_string())
        .collect();
    let session = cookies
        .iter()
        .find(|c| c.starts_with("ursa_session="))
        .unwrap();
    assert!(
        session.contains("HttpOnly") && session.contains("SameSite=Strict"),
        "{session}"
    );
    let csrf_cookie = cookies
        .iter()
        .find(|c| c.starts_with("ursa_csrf="))
        .unwrap();
    assert!(!csrf_cookie.contains("HttpOnly") && csrf_cookie.contains("SameSite=Strict"));
    let csrf = csrf_token(&write);
    assert!(csrf_cookie.starts_with(&format!("ursa_csrf={csrf};")));
    let cookie = format!("ursa_session={write}; ursa_csrf={csrf}");
    let r = client
        .get(format!("{http}/jobs"))
        .header("cookie", &cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);

    // A write with the cookie alone (what a forged form would send) is refused; with the
    // CSRF header the page's script adds, it goes through.
    let body = json!({"features": [[0.0], [1.0]]});
    let post = |csrf: Option<&str>| {
        let mut r = client
            .post(format!("{http}/v1/datasets"))
            .header("cookie", &cookie)
            .json(&body);
        if let Some(c) = csrf {
            r = r.header("x-csrf-token", c);
        }
        r.send()
    };
    let r = post(None).await.unwrap();
    assert_eq!(r.status(), StatusCode::FORBIDDEN);
    assert!(r.text().await.unwrap().contains("CSRF"));
    let r = post(Some("0123456789abcdef0123456789abcdef"))
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::FORBIDDEN);
    let r = post(Some(&csrf)).await.unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    // Logging out clears both cookies.
    let r = client
        .post(format!("{http}/logout"))
        .header("cookie", &cookie)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::SEE_OTHER);
    assert!(
        r.headers()
            .get_all("set-cookie")
            .iter()
            .all(|v| v.to_str().unwrap().contains("Max-Age=0"))
    );
    s.shutdown().await;
}

#[tokio::test]
async fn off_loopback_without_a_token_ursa_refuses_to_start() {
    use ursa::server::auth_policy;
    use ursa::service::auth::AuthPolicy;
    let dir = tempfile::tempdir().unwrap();
    let mut config = common::serve_config(dir.path());
    assert_eq!(
        auth_policy(&config, false).unwrap(),
        AuthPolicy::WhenTokensExist
    );
    config.http_addr = "0.0.0.0:0".parse().unwrap();
    let e = auth_policy(&config, false).unwrap_err().to_string();
    assert!(
        e.contains("refusing to serve") && e.contains("--insecure-no-auth"),
        "{e}"
    );
    assert!(!e.contains('\n'), "one line: {e}");
    assert_eq!(auth_policy(&config, true).unwrap(), AuthPolicy::Always);
    config.insecure_no_auth = true;
    assert_eq!(auth_policy(&config, false).unwrap(), AuthPolicy::Off);

    // The binary says so and exits, without binding anything.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"))
        .args([
            "serve",
            "--http-addr",
            "0.0.0.0:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .arg("--data-dir")
        .arg(dir.path())
        .env_remove("URSA_INSECURE_NO_AUTH")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("refusing to serve") && stderr.contains("--insecure-no-auth"),
        "{stderr}"
    );
    // `ursa tokens create` prints a token once, then the server starts off loopback.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"))
        .args([
            "tokens",
            "create",
            "--scope",
            "admin",
            "--name",
            "me",
            "--data-dir",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed = String::from_utf8(out.stdout).unwrap();
    assert!(
        printed.trim().starts_with("ursa_") && printed.lines().count() == 1,
        "{printed}"
    );
    let store = ursa::store::sqlite::SqliteStore::open(&dir.path().join("ursa.db"))
        .await
        .unwrap();
    assert!(ursa::store::TokenStore::has_tokens(&store).await.unwrap());
}

/// A self-signed certificate for 127.0.0.1 made with `openssl`, or None (skipped, or a
/// failure under URSA_REQUIRE_FIXTURES) when the tool is missing.
fn self_signed(dir: &std::path::Path) -> Option<(std::path::PathBuf, std::path::PathBuf)> {
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    let args = [
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-days",
        "2",
        "-subj",
        "/CN=ursa-test",
        "-addext",
        "subjectAltName=IP:127.0.0.1",
        "-addext",
        "basicConstraints=critical,CA:FALSE",
        "-keyout",
        key.to_str().unwrap(),
        "-out",
        cert.to_str().unwrap(),
    ];
    common::tool(
        "openssl",
        &args,
        "the TLS test makes its certificate with it",
    )
    .then_some((cert, key))
}

#[tokio::test(flavor = "multi_thread")]
async fn both_listeners_speak_tls_with_the_given_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let Some((cert, key)) = self_signed(dir.path()) else {
        return;
    };
    let mut config = common::serve_config(&dir.path().join("data"));
    config.tls_cert = Some(cert.clone());
    config.tls_key = Some(key);
    let s = common::start_server(&config).await;
    let https = s.http.replace("http://", "https://");
    let pem = std::fs::read(&cert).unwrap();
    let client = reqwest::Client::builder()
        .add_root_certificate(reqwest::Certificate::from_pem(&pem).unwrap())
        .use_rustls_tls()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let r = client.get(format!("{https}/healthz")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    // HTTP/2 through ALPN, as browsers and gRPC clients negotiate it.
    let r = client.get(format!("{https}/v1/jobs")).send().await.unwrap();
    assert_eq!(r.version(), reqwest::Version::HTTP_2);
    // The CLI, trusting the certificate with --ca-cert.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ursa"))
        .args(["--server", &https, "--json", "--ca-cert"])
        .arg(&cert)
        .args(["jobs", "list"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Plain text on the TLS port gets nowhere.
    assert!(reqwest::get(format!("{}/healthz", s.http)).await.is_err());
    // The dashboard's cookies are Secure.
    let login = client
        .post(format!("{https}/login"))
        .form(&[("token", "anything")])
        .send()
        .await
        .unwrap();
    assert_eq!(login.status(), StatusCode::SEE_OTHER);
    let cookies: Vec<&str> = login
        .headers()
        .get_all("set-cookie")
        .iter()
        .map(|v| v.to_str().unwrap())
        .collect();
    assert_eq!(cookies.len(), 2);
    assert!(
        cookies.iter().all(|c| c.ends_with("; Secure")),
        "{cookies:?}"
    );
    // gRPC over TLS, checked against the same certificate.
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&pem))
        .domain_name("127.0.0.1");
    let channel = tonic::transport::Channel::from_shared(s.grpc.replace("http://", "https://"))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    JobServiceClient::new(channel)
        .list_jobs(ListJobsRequest::default())
        .await
        .unwrap();
    s.shutdown().await;
}
