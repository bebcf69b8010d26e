//! Deployment as an operator does it: the container image's command line run natively, and the
//! configuration file.
//!
//! No Docker engine runs here, so the test reads `docker/Dockerfile` itself (its runtime
//! stage's `ENV`, `ENTRYPOINT`, `CMD`, `HEALTHCHECK`, `VOLUME`, `USER`, `EXPOSE`) and runs that
//! command with that environment as the current user, a scratch directory standing in for the
//! volume and a free port for the exposed one: the image and the binary cannot drift apart.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use slamd::client::SlamClient;

use crate::support;
use support::TempDir;

/// The runtime stage of the Dockerfile, as the test needs it.
#[derive(Debug, Default)]
struct Image {
    env: BTreeMap<String, String>,
    entrypoint: Vec<String>,
    cmd: Vec<String>,
    healthcheck: Vec<String>,
    volume: Vec<String>,
    user: String,
    expose: Vec<u16>,
}

/// `["a", "b"]` (the exec form; the test refuses the shell form, which needs a shell the
/// slim image may lack).
fn exec_form(s: &str) -> Vec<String> {
    serde_json::from_str(s.trim()).unwrap_or_else(|e| panic!("not an exec-form array: {s}: {e}"))
}

fn image() -> Image {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docker/Dockerfile");
    let text = std::fs::read_to_string(path).expect("docker/Dockerfile");
    // Logical lines: comments dropped, continuations joined.
    let mut lines = Vec::new();
    let mut cur = String::new();
    for raw in text.lines() {
        let l = raw.trim();
        if l.starts_with('#') || (l.is_empty() && cur.is_empty()) {
            continue;
        }
        match l.strip_suffix('\\') {
            Some(head) => cur.push_str(head),
            None => {
                cur.push_str(l);
                lines.push(std::mem::take(&mut cur));
            }
        }
    }
    let mut img = Image::default();
    for l in lines {
        let (instr, rest) = l.split_once(char::is_whitespace).unwrap_or((&l, ""));
        let rest = rest.trim();
        match instr.to_ascii_uppercase().as_str() {
            // Only the last stage is the image.
            "FROM" => img = Image::default(),
            "ENV" => {
                for kv in rest.split_whitespace() {
                    let (k, v) = kv.split_once('=').expect("ENV KEY=VALUE");
                    img.env.insert(k.into(), v.into());
                }
            }
            "ENTRYPOINT" => img.entrypoint = exec_form(rest),
            "CMD" => img.cmd = exec_form(rest),
            "HEALTHCHECK" => {
                let at = rest.find("CMD").expect("HEALTHCHECK … CMD [...]");
                img.healthcheck = exec_form(&rest[at + 3..]);
            }
            "VOLUME" => img.volume = exec_form(rest),
            "USER" => img.user = rest.into(),
            "EXPOSE" => {
                img.expose = rest
                    .split_whitespace()
                    .map(|p| p.parse().unwrap())
                    .collect()
            }
            _ => {}
        }
    }
    img
}

fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    l.local_addr().expect("addr").port()
}

/// The image's environment on this machine: the volume's path under `volume`, the exposed port
/// replaced by `port`.
fn native_env(img: &Image, volume: &Path, port: u16) -> BTreeMap<String, String> {
    let vol = &img.volume[0];
    let exposed = img.expose[0].to_string();
    img.env
        .iter()
        .map(|(k, v)| {
            let v = v.replace(vol.as_str(), volume.to_str().unwrap());
            let v = match v.strip_suffix(&format!(":{exposed}")) {
                Some(host) => format!("{host}:{port}"),
                None => v,
            };
            (k.clone(), v)
        })
        .collect()
}

/// `argv` of the image, with `slamd` the binary under test.
fn command(argv: &[String], env: &BTreeMap<String, String>, log: &Path) -> Command {
    assert_eq!(argv[0], "slamd", "the image runs the slamd binary");
    let mut c = Command::new(env!("CARGO_BIN_EXE_slamd"));
    c.args(&argv[1..])
        .env_clear()
        .env("PATH", std::env::var("PATH").unwrap_or_default())
        .env("RUST_LOG", "slamd=info")
        .envs(env)
        .stdout(Stdio::from(
            std::fs::File::create(log.with_extension("out")).unwrap(),
        ))
        .stderr(Stdio::from(std::fs::File::create(log).unwrap()));
    c
}

/// What a process started by [`command`] printed: its log lines go to stdout.
fn output(log: &Path) -> String {
    std::fs::read_to_string(log.with_extension("out")).unwrap_or_default()
        + &std::fs::read_to_string(log).unwrap_or_default()
}

struct Running(Child);
impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs the HEALTHCHECK command until it passes (the image's start period), or panics.
fn until_healthy(img: &Image, env: &BTreeMap<String, String>, dir: &Path, server: &mut Child) {
    let t0 = Instant::now();
    loop {
        let ok = command(&img.healthcheck, env, &dir.join("health.log"))
            .status()
            .expect("run the healthcheck")
            .success();
        if ok {
            return;
        }
        if let Ok(Some(st)) = server.try_wait() {
            panic!(
                "the image's command exited ({st}):\n{}",
                output(&dir.join("server.log"))
            );
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "never healthy");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn generated_token(volume: &Path, env: &BTreeMap<String, String>, role: &str) -> String {
    let path = PathBuf::from(&env["SLAMD_TOKENS"]);
    assert!(
        path.starts_with(volume),
        "the generated tokens live in the volume"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("tokens file")).unwrap();
    doc["tokens"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["role"] == role)
        .and_then(|t| t["token"].as_str())
        .expect("a token of that role")
        .to_string()
}

#[test]
fn the_image_serves_the_network_with_tokens_and_keeps_sessions_across_restarts() {
    let img = image();
    assert!(
        !img.user.is_empty() && !img.user.starts_with("root") && !img.user.starts_with('0'),
        "the image runs as a non-root user"
    );
    assert_eq!(img.healthcheck[..2], ["slamd", "healthcheck"]);
    let data = PathBuf::from(&img.env["SLAMD_DATA_DIR"]);
    assert!(
        data.starts_with(&img.volume[0]),
        "the data directory is on the volume"
    );
    assert!(
        img.env["SLAMD_ADDR"].starts_with("0.0.0.0:"),
        "the image serves the network"
    );

    let dir = TempDir::new("deploy-image");
    let volume = dir.path().join("volume");
    std::fs::create_dir_all(&volume).unwrap();
    let port = free_port();
    let env = native_env(&img, &volume, port);
    let argv: Vec<String> = img.entrypoint.iter().chain(&img.cmd).cloned().collect();

    let rt = tokio::runtime::Runtime::new().unwrap();
    let base = format!("http://127.0.0.1:{port}");
    let id = {
        let mut server = Running(
            command(&argv, &env, &dir.path().join("server.log"))
                .spawn()
                .unwrap(),
        );
        until_healthy(&img, &env, dir.path(), &mut server.0);
        // The first start made a tokens file, private to its user, and logged the admin token.
        let tokens = PathBuf::from(&env["SLAMD_TOKENS"]);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&tokens).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "the tokens file is readable by its owner only");
        }
        let admin = generated_token(&volume, &env, "admin");
        let log = output(&dir.path().join("server.log"));
        assert!(
            log.contains(&admin),
            "the first start logs the admin token:\n{log}"
        );
        let write = generated_token(&volume, &env, "write");
        let id = rt.block_on(async {
            let anon = SlamClient::new(&base);
            let e = anon
                .list_sessions()
                .await
                .expect_err("no token, no sessions");
            assert!(e.to_string().contains("401"), "{e}");
            let robot = SlamClient::new(&base).with_token(write.clone());
            let s = robot
                .create_session(&Default::default())
                .await
                .expect("a write token creates sessions");
            s.id
        });
        // docker stop: SIGTERM, a clean exit.
        let pid = server.0.id().to_string();
        assert!(Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success());
        let t0 = Instant::now();
        let status = loop {
            if let Some(st) = server.0.try_wait().unwrap() {
                break st;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "SIGTERM did not stop the server"
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(status.success(), "a clean exit on SIGTERM: {status}");
        id
    };
    // The upgrade path: a new container over the same volume keeps the tokens and the sessions.
    let mut server = Running(
        command(&argv, &env, &dir.path().join("server2.log"))
            .spawn()
            .unwrap(),
    );
    until_healthy(&img, &env, dir.path(), &mut server.0);
    let write = generated_token(&volume, &env, "write");
    rt.block_on(async {
        let robot = SlamClient::new(&base).with_token(write);
        let s = robot
            .get_session(&id)
            .await
            .expect("the session survived the restart");
        assert_eq!(s.id, id);
    });
    let log = output(&dir.path().join("server2.log"));
    assert!(
        !log.contains("created a tokens file"),
        "an existing tokens file is kept:\n{log}"
    );
}

#[test]
fn the_image_runs_the_demo_with_its_generated_tokens() {
    let img = image();
    let dir = TempDir::new("deploy-demo");
    let volume = dir.path().join("volume");
    std::fs::create_dir_all(&volume).unwrap();
    let port = free_port();
    let env = native_env(&img, &volume, port);
    let argv: Vec<String> = img
        .entrypoint
        .iter()
        .cloned()
        .chain(
            [
                "demo",
                "--no-persist",
                "--robots",
                "1",
                "--duration",
                "3",
                "--speed",
                "5",
            ]
            .map(String::from),
        )
        .collect();
    let log = dir.path().join("demo.log");
    let out = command(&argv, &env, &log).output().expect("run the demo");
    let stdout = std::fs::read_to_string(log.with_extension("out")).unwrap();
    assert!(
        out.status.success(),
        "demo failed:\n{stdout}\n{}",
        std::fs::read_to_string(&log).unwrap()
    );
    let read = generated_token(&volume, &env, "read");
    assert!(
        stdout.contains(&format!("/#token={read}")),
        "the demo prints a dashboard link with the read token:\n{stdout}"
    );
    assert!(stdout.contains(", 0 error(s)"), "{stdout}");
}

/// `--config FILE`: every key is a long flag; a flag beats its environment variable, which
/// beats the file; an unknown key stops the start.
#[test]
fn config_file_keys_are_flags_with_flag_over_env_over_file() {
    let dir = TempDir::new("deploy-config");
    let file_port = free_port();
    let cfg = dir.path().join("slamd.toml");
    std::fs::write(
        &cfg,
        format!(
            "addr = \"127.0.0.1:{file_port}\"\nno_persist = true\nmax_steps_per_batch = 2\n\
             request_timeout = 5.5\n"
        ),
    )
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let run = |args: &[&str], env: &[(&str, String)], port: u16| {
        let log = dir.path().join(format!("cfg-{port}.log"));
        let mut c = Command::new(env!("CARGO_BIN_EXE_slamd"));
        c.arg("serve")
            .args(args)
            .current_dir(dir.path())
            .env("RUST_LOG", "slamd=info")
            .stderr(Stdio::from(std::fs::File::create(&log).unwrap()));
        for (k, v) in env {
            c.env(k, v);
        }
        let server = Running(c.spawn().unwrap());
        let base = format!("http://127.0.0.1:{port}");
        let limit = rt.block_on(async {
            let client = SlamClient::new(&base);
            let t0 = Instant::now();
            while client.health().await.is_err() {
                assert!(
                    t0.elapsed() < Duration::from_secs(30),
                    "not serving on {port}"
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            // The batch limit tells which value won: three steps against a limit of 2.
            let s = client.create_session(&Default::default()).await.unwrap();
            let steps: Vec<slamd::http::dto::StepDto> = (0..3)
                .map(|_| serde_json::from_str(r#"{"control":{"v":1,"w":0,"dt":0.1}}"#).unwrap())
                .collect();
            client.post_steps(&s.id, &steps).await.is_err()
        });
        drop(server);
        limit
    };
    // The file alone: its address, its batch limit, in memory.
    assert!(run(&["--config", cfg.to_str().unwrap()], &[], file_port));
    assert!(
        !dir.path().join("data").exists(),
        "no_persist = true from the file"
    );
    // The environment beats the file; the flag beats both.
    let env_port = free_port();
    assert!(run(
        &["--config", cfg.to_str().unwrap()],
        &[("SLAMD_ADDR", format!("127.0.0.1:{env_port}"))],
        env_port
    ));
    let flag_port = free_port();
    assert!(!run(
        &[
            "--config",
            cfg.to_str().unwrap(),
            "--addr",
            &format!("127.0.0.1:{flag_port}"),
            "--max-steps-per-batch",
            "10"
        ],
        &[("SLAMD_ADDR", format!("127.0.0.1:{env_port}"))],
        flag_port
    ));
    // SLAMD_CONFIG names the file too.
    let p = free_port();
    assert!(run(
        &["--addr", &format!("127.0.0.1:{p}")],
        &[("SLAMD_CONFIG", cfg.display().to_string())],
        p
    ));

    // Unknown keys and wrong types stop the start with a message naming the key.
    for (body, what) in [
        ("adress = \"127.0.0.1:1\"\n", "adress"),
        ("no_persist = \"yes\"\n", "no_persist"),
        ("max_sessions = { a = 1 }\n", "max_sessions"),
    ] {
        std::fs::write(&cfg, body).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_slamd"))
            .args(["serve", "--config", cfg.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(what), "{body}: {err}");
    }
}

/// The README's tokens example is a file that works as written, and the README shows it as it is.
#[test]
fn the_readme_tokens_example_loads_as_written() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let file = root.join("docs/tokens.example.json");
    let tokens = slamd::http::auth::Tokens::load(&file).expect("the example loads");
    assert_eq!(tokens.len(), 3);
    let text = std::fs::read_to_string(&file).unwrap();
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    assert!(
        readme.contains(text.trim()),
        "the README's tokens example differs from docs/tokens.example.json"
    );
}
