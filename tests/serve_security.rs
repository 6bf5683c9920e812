#![allow(clippy::unwrap_used)]
//! The server's security, end to end on a real port: TLS with a CA made at test time, mutual TLS
//! refusing clients without a certificate from the configured CA, bearer tokens (missing, wrong,
//! right; health open for probes unless configured otherwise), and `wmunit rollout` as the
//! client over TLS with a token.

mod serve_support;

use std::process::ExitCode;

use serve_support::TestServer;
use serve_support::pki::Pki;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};
use wmunit_proto::v1 as pb;
use wmunit_proto::v1::world_model_client::WorldModelClient;
use wmunit_server::{Auth, OpenService, ServerConfig, ServerTls};

fn tls_server(pki: &Pki, mutual: bool, auth: Option<Auth>) -> TestServer {
    TestServer::start(ServerConfig {
        tls: Some(pki.server_tls(mutual)),
        auth,
        ..ServerConfig::default()
    })
}

/// A TLS channel trusting `ca`, optionally presenting a client certificate.
fn connect(
    s: &TestServer,
    ca: &std::path::Path,
    identity: Option<(&std::path::Path, &std::path::Path)>,
) -> Result<Channel, String> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(Pki::read(ca)))
        .domain_name("localhost");
    if let Some((c, k)) = identity {
        tls = tls.identity(Identity::from_pem(Pki::read(c), Pki::read(k)));
    }
    s.rt.block_on(async {
        let ch = Endpoint::from_shared(s.url.clone())
            .unwrap()
            .tls_config(tls)
            .map_err(|e| e.to_string())?
            .connect()
            .await
            .map_err(|e| format!("{e:?}"))?;
        // A handshake the server refuses may only show on the first call.
        WorldModelClient::new(ch.clone())
            .get_model_info(pb::GetModelInfoRequest {})
            .await
            .map_err(|e| format!("{e:?}"))?;
        Ok(ch)
    })
}

#[test]
fn tls_serves_trusted_clients_and_refuses_plaintext_and_strangers() {
    let dir = tempfile::tempdir().unwrap();
    let pki = Pki::write(dir.path());
    let s = tls_server(&pki, false, None);
    assert!(s.url.starts_with("https://"), "{}", s.url);
    connect(&s, &pki.ca, None).expect("a client trusting the CA gets the model's info");

    // Plain HTTP/2 to the TLS port gets no answer.
    let plain = s.rt.block_on(async {
        let url = s.url.replace("https://", "http://");
        match Endpoint::from_shared(url).unwrap().connect().await {
            Err(_) => true,
            Ok(ch) => WorldModelClient::new(ch)
                .get_model_info(pb::GetModelInfoRequest {})
                .await
                .is_err(),
        }
    });
    assert!(plain, "plaintext was answered on the TLS port");

    // A client trusting another CA refuses the server's certificate.
    let err = connect(&s, &pki.rogue_ca, None).expect_err("another CA");
    assert!(!err.contains("Unauthenticated"), "{err}");
    s.shutdown();
}

#[test]
fn mutual_tls_needs_a_client_certificate_from_the_ca() {
    let dir = tempfile::tempdir().unwrap();
    let pki = Pki::write(dir.path());
    let s = tls_server(&pki, true, None);
    connect(&s, &pki.ca, None).expect_err("no client certificate");
    connect(&s, &pki.ca, Some((&pki.rogue_cert, &pki.rogue_key)))
        .expect_err("a certificate from another CA");
    connect(&s, &pki.ca, Some((&pki.client_cert, &pki.client_key)))
        .expect("the CA's client certificate is accepted");
    s.shutdown();
}

fn token_request<T>(msg: T, token: Option<&str>) -> tonic::Request<T> {
    let mut req = tonic::Request::new(msg);
    if let Some(t) = token {
        req.metadata_mut()
            .insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    req
}

#[test]
fn bearer_tokens_guard_the_model_but_not_the_probes() {
    let dir = tempfile::tempdir().unwrap();
    let pki = Pki::write(dir.path());
    let auth = Auth::new(
        &["s3cret-token".into(), "second".into()],
        vec![OpenService::Health, OpenService::Reflection],
    )
    .unwrap();
    let s = tls_server(&pki, false, Some(auth));
    // `connect` calls the model without a token, so it must fail, and with UNAUTHENTICATED.
    let err = connect(&s, &pki.ca, None).expect_err("no token");
    assert!(err.contains("Unauthenticated"), "{err}");

    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(Pki::read(&pki.ca)))
        .domain_name("localhost");
    let ch = s.rt.block_on(async {
        Endpoint::from_shared(s.url.clone())
            .unwrap()
            .tls_config(tls)
            .unwrap()
            .connect()
            .await
            .unwrap()
    });
    let info = |token: Option<&str>| {
        s.rt.block_on(
            WorldModelClient::new(ch.clone())
                .get_model_info(token_request(pb::GetModelInfoRequest {}, token)),
        )
    };
    for (token, what) in [
        (None, "missing"),
        (Some("s3cret"), "wrong"),
        (Some(""), "empty"),
    ] {
        let status = info(token).expect_err(what);
        assert_eq!(
            status.code(),
            tonic::Code::Unauthenticated,
            "{what}: {status:?}"
        );
    }
    info(Some("s3cret-token")).expect("the first token");
    info(Some("second")).expect("the second token");

    // Health answers without a token (probes).
    let health = s.rt.block_on(
        HealthClient::new(ch.clone()).check(token_request(HealthCheckRequest::default(), None)),
    );
    assert_eq!(
        health.unwrap().into_inner().status,
        ServingStatus::Serving as i32
    );
    s.shutdown();

    // With nothing open, health needs the token too.
    let auth = Auth::new(&["s3cret-token".into()], vec![]).unwrap();
    let s = TestServer::start(ServerConfig {
        auth: Some(auth),
        ..ServerConfig::default()
    });
    let ch = s.channel();
    let check = |token| {
        s.rt.block_on(
            HealthClient::new(ch.clone())
                .check(token_request(HealthCheckRequest::default(), token)),
        )
    };
    assert_eq!(
        check(None).unwrap_err().code(),
        tonic::Code::Unauthenticated
    );
    check(Some("s3cret-token")).expect("health with the token");
    s.shutdown();
}

#[test]
fn wmunit_rollout_connects_over_tls_with_a_token() {
    let dir = tempfile::tempdir().unwrap();
    let pki = Pki::write(dir.path());
    let token = dir.path().join("token.txt");
    std::fs::write(&token, "# the service token\ns3cret-token\n").unwrap();
    let auth = Auth::from_file(&token, vec![OpenService::Health]).unwrap();
    let s = tls_server(&pki, false, Some(auth));
    std::fs::write(dir.path().join("obs.png"), serve_support::png(32, 32)).unwrap();
    let rows: Vec<Vec<f32>> = (0..4).map(|i| vec![0.01 * i as f32; 5]).collect();
    std::fs::write(
        dir.path().join("actions.json"),
        serde_json::json!({ "state": [0.0, 0.1, 0.2, 0.3, 0.4], "actions": rows }).to_string(),
    )
    .unwrap();
    let port = s.url.rsplit(':').next().unwrap().to_string();
    let path = |p: &std::path::Path| p.display().to_string();
    let run = |url: &str, extra: &[String]| {
        let mut args: Vec<String> = [
            "wmunit",
            "rollout",
            "--server",
            url,
            "--embodiment",
            "humanoid",
            "--steps",
            "1",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        for (flag, p) in [
            ("--obs", dir.path().join("obs.png")),
            ("--actions", dir.path().join("actions.json")),
            ("--out", dir.path().join("out.gif")),
        ] {
            args.extend([flag.to_string(), path(&p)]);
        }
        args.extend(extra.iter().cloned());
        wmunit_cli::main_with_args(args)
    };
    let url = format!("https://localhost:{port}");
    let ca = ["--tls-ca".to_string(), path(&pki.ca)];
    let tok = ["--token-file".to_string(), path(&token)];
    assert_eq!(
        run(&url, &[ca.clone(), tok.clone()].concat()),
        ExitCode::SUCCESS
    );
    assert_eq!(
        wmunit_video::read_video(&dir.path().join("out.gif"))
            .unwrap()
            .len(),
        5
    );
    // Without the token (the server refuses), without the CA (the client refuses https://
    // without one) or with http:// and a CA (the client refuses): an error, not a panic.
    assert_eq!(run(&url, &ca), ExitCode::FAILURE);
    assert_eq!(run(&url, &tok), ExitCode::FAILURE);
    assert_eq!(
        run(&format!("http://localhost:{port}"), &[ca, tok].concat()),
        ExitCode::FAILURE
    );
    s.shutdown();
}

#[test]
fn bad_security_files_are_named_in_the_error() {
    let dir = tempfile::tempdir().unwrap();
    let pki = Pki::write(dir.path());
    let missing = dir.path().join("missing.pem");
    let err = ServerTls::from_files(&missing, &pki.server_key, None).unwrap_err();
    assert!(err.to_string().starts_with("--tls-cert "), "{err}");
    // A key given where the certificate belongs, and the other way round.
    let err = ServerTls::from_files(&pki.server_key, &pki.server_key, None).unwrap_err();
    assert!(err.to_string().contains("CERTIFICATE"), "{err}");
    let err = ServerTls::from_files(&pki.server_cert, &pki.server_cert, None).unwrap_err();
    assert!(err.to_string().starts_with("--tls-key"), "{err}");
    let err = ServerTls::from_files(&pki.server_cert, &pki.server_key, Some(&missing)).unwrap_err();
    assert!(err.to_string().starts_with("--tls-client-ca"), "{err}");
    let empty = dir.path().join("empty.txt");
    std::fs::write(&empty, "# nothing\n\n").unwrap();
    let err = Auth::from_file(&empty, vec![]).unwrap_err();
    assert!(err.starts_with("--auth-token-file"), "{err}");

    // (`wmunit serve` checks these before loading a model: clients/src/serve.rs's tests.)
    let serve = |extra: &[&str]| {
        let mut args = vec!["wmunit", "serve", "--checkpoint", "no-such-checkpoint"];
        args.extend_from_slice(extra);
        wmunit_cli::main_with_args(args)
    };
    let key = pki.server_key.display().to_string();
    // --tls-cert without --tls-key is a usage error (exit 2).
    assert_eq!(serve(&["--tls-cert", &key]), ExitCode::from(2));
}
