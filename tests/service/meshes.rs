//! Uploaded meshes: their records and warnings, restarts on the same data directory, retried
//! preprocessing, one server a data directory, and deletion and retention of every stored file.

use super::*;

/// Whether the servers on `data` keep anything under `key`.
fn is_stored(data: &Path, key: &str) -> bool {
    blobs_of(data).get(key).unwrap().is_some()
}

/// Whether any of model `id`'s files are left in the servers' store on `data`.
fn model_files_left(data: &Path, id: &str) -> bool {
    blobs_of(data)
        .list("models")
        .unwrap()
        .iter()
        .any(|k| k.starts_with(&format!("{id}/")) || k.starts_with(&format!("{id}.")))
}

/// A data and a models directory with two shipped models, `a-model` and `b-model`.
fn two_model_dirs() -> (TempDir, TempDir) {
    let (data, models) = (temp_dir("restart-data"), temp_dir("restart-models"));
    shipped_model(&models, "a-model");
    shipped_model(&models, "b-model");
    (data, models)
}

/// The first start creates the database and copies the shipped models in; the default can be
/// switched and a model deleted (its files with it), and the switch survives a restart.
#[test]
fn shipped_models_are_registered_and_the_default_switch_survives_a_restart() {
    let (data, models) = two_model_dirs();
    let c = client();
    let srv = TestServer::start(settings(&data, &models));
    assert!(
        shared_stores() || data.join("heatcorr.sqlite3").is_file(),
        "first start creates the database"
    );
    assert!(
        is_stored(
            &data,
            &format!("{}/weights.safetensors", model_key(&data, "a-model"))
        ),
        "shipped model copied into the data dir"
    );
    let list = ok_json(
        c.get(srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(list["default"], "a-model");
    assert_eq!(list["models"].as_array().unwrap().len(), 2);
    let m = ok_json(
        c.post(srv.url("/v1/models/b-model/default"))
            .send()
            .unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["default"], true);
    assert_eq!(
        c.delete(srv.url("/v1/models/a-model"))
            .send()
            .unwrap()
            .status(),
        204
    );
    assert!(!model_files_left(&data, "a-model"));
    srv.stop();
    let srv = TestServer::start(settings(&data, &models));
    let list = ok_json(
        c.get(srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(
        list["default"], "b-model",
        "the default switch survives a restart"
    );
    srv.stop();
}

/// The same bytes uploaded again, raw or multipart, are the same mesh; it is preprocessed and its
/// shape stored.
#[test]
fn uploads_are_content_addressed_whatever_the_transport() {
    let (data, models) = two_model_dirs();
    let c = client();
    let srv = TestServer::start(settings(&data, &models));
    let off = icosphere_off(2);
    let first = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(off.clone())
            .send()
            .unwrap(),
        201,
        "Mesh",
    );
    assert_eq!(first["vertices"], 162);
    assert_eq!(first["faces"], 320);
    assert_eq!(first["format"], "off");
    let again = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(off.clone())
            .send()
            .unwrap(),
        200,
        "Mesh",
    );
    assert_eq!(again["id"], first["id"]);
    let form = reqwest::blocking::multipart::Form::new().part(
        "file",
        reqwest::blocking::multipart::Part::text(off.clone()).file_name("sphere.off"),
    );
    let multi = ok_json(
        c.post(srv.url("/v1/meshes"))
            .multipart(form)
            .send()
            .unwrap(),
        200,
        "Mesh",
    );
    assert_eq!(
        multi["id"], first["id"],
        "same bytes, same id, whatever the transport"
    );
    let id = first["id"].as_str().unwrap().to_string();
    let m = wait_mesh(&c, &srv, &id);
    assert_eq!(m["status"], "ready", "{m}");
    assert!(
        m["report"]["eigen_residual_max"].as_f64().unwrap() < 1e-6,
        "{m}"
    );
    assert!(
        is_stored(&data, &format!("shapes/{id}.shape")),
        "the shape is cached on disk"
    );
    srv.stop();
}

/// Every mesh format uploads (its format recorded); a broken file is a 422 of its own type.
#[test]
fn every_mesh_format_uploads_and_a_broken_file_is_422() {
    let (data, models) = two_model_dirs();
    let c = client();
    let srv = TestServer::start(settings(&data, &models));
    let sphere = heatcorr::mesh::generate::icosphere(1);
    for f in [Format::Obj, Format::Ply, Format::Glb, Format::Gltf] {
        let bytes = heatcorr::mesh::io::write_mesh(&sphere, f);
        let m = ok_json(
            c.post(srv.url("/v1/meshes")).body(bytes).send().unwrap(),
            201,
            "Mesh",
        );
        assert_eq!(m["format"], f.extension(), "{m}");
        assert_eq!(m["vertices"], 42, "{m}");
        let m = wait_mesh(&c, &srv, m["id"].as_str().unwrap());
        assert_eq!(m["status"], "ready", "{m}");
    }
    let broken = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n";
    let p = problem(
        c.post(srv.url("/v1/meshes")).body(broken).send().unwrap(),
        422,
    );
    assert_eq!(
        p["type"], "urn:heatcorr:problem:mesh-index-out-of-range",
        "{p}"
    );
    let list = ok_json(
        c.get(srv.url("/v1/meshes")).send().unwrap(),
        200,
        "MeshList",
    );
    assert_eq!(list["meshes"].as_array().unwrap().len(), 4);
    srv.stop();
}

/// A mesh is still there, ready, after a restart on the same data directory, and can then be
/// deleted.
#[test]
fn a_mesh_survives_a_restart_and_can_then_be_deleted() {
    let (data, models) = two_model_dirs();
    let c = client();
    let srv = TestServer::start(settings(&data, &models));
    let off = icosphere_off(2);
    let id = ok_json(
        c.post(srv.url("/v1/meshes")).body(off).send().unwrap(),
        201,
        "Mesh",
    )["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(wait_mesh(&c, &srv, &id)["status"], "ready");
    srv.stop();
    let srv = TestServer::start(settings(&data, &models));
    let m = ok_json(
        c.get(srv.url(&format!("/v1/meshes/{id}"))).send().unwrap(),
        200,
        "Mesh",
    );
    assert_eq!(m["status"], "ready");
    assert_eq!(
        c.delete(srv.url(&format!("/v1/meshes/{id}")))
            .send()
            .unwrap()
            .status(),
        204
    );
    problem(
        c.get(srv.url(&format!("/v1/meshes/{id}"))).send().unwrap(),
        404,
    );
    srv.stop();
}

#[test]
fn a_second_server_on_one_data_directory_is_refused() {
    let (data, models) = (temp_dir("lock-data"), temp_dir("lock-models"));
    let first = TestServer::start(settings(&data, &models));
    let second = first.rt.block_on(Server::start(settings(&data, &models)));
    let Err(e) = second else {
        panic!("a second server started on the same data directory");
    };
    assert!(
        e.to_string().contains("in use by another heatcorr server"),
        "{e}"
    );
    first.stop();
    // once the first has stopped, the directory is free
    TestServer::start(settings(&data, &models)).stop();
}

#[test]
fn a_failed_mesh_is_preprocessed_again_when_uploaded_again() {
    if shared_stores() {
        // an object store has no directory to put a file in the place of
        crate::common::note(
            "runs on the data directory only: its fault is a file where the shapes directory was",
        );
        return;
    }
    let (data, models) = (temp_dir("retry-data"), temp_dir("retry-models"));
    let srv = TestServer::start(settings(&data, &models));
    let c = client();
    // a transient fault: the shapes directory cannot be written (a file in its place)
    let shapes = data.join("shapes");
    std::fs::remove_dir_all(&shapes).unwrap();
    std::fs::write(&shapes, b"in the way").unwrap();
    let bytes = icosphere_off(2).into_bytes();
    let m = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(bytes.clone())
            .send()
            .unwrap(),
        201,
        "Mesh",
    );
    let id = m["id"].as_str().unwrap().to_string();
    let failed = wait_mesh(&c, &srv, &id);
    assert_eq!(failed["status"], "failed", "{failed}");
    assert!(failed["error"]
        .as_str()
        .unwrap()
        .contains("storing the shape"));
    // fixed; the same upload is preprocessed again (202), not answered with the old failure
    std::fs::remove_file(&shapes).unwrap();
    std::fs::create_dir_all(&shapes).unwrap();
    let again = ok_json(
        c.post(srv.url("/v1/meshes"))
            .body(bytes.clone())
            .send()
            .unwrap(),
        202,
        "Mesh",
    );
    assert_eq!(again["id"], id.as_str());
    assert_eq!(again["status"], "preprocessing");
    assert_eq!(wait_mesh(&c, &srv, &id)["status"], "ready");
    // a ready mesh uploaded again is left alone (200)
    ok_json(
        c.post(srv.url("/v1/meshes")).body(bytes).send().unwrap(),
        200,
        "Mesh",
    );
    srv.stop();
}

/// Every file of the servers on `dir` but the database's: under the data directory, relative to
/// it, and under shared stores also each object in the bucket (`s3:` and its key) but the local
/// copies of models fetched from it.
fn data_files(dir: &Path) -> BTreeSet<String> {
    let mut out = data_dir_files(dir);
    if shared_stores() {
        out.retain(|f| !f.starts_with("cache/"));
        let blobs = blobs_of(dir);
        for top in [
            "uploads",
            "shapes",
            "correspondences",
            "models",
            "checkpoints",
        ] {
            for key in blobs.list(top).unwrap() {
                out.insert(format!("s3:{top}/{key}"));
            }
        }
    }
    out
}

/// Every file under `dir` except the database's, relative to it.
fn data_dir_files(dir: &Path) -> BTreeSet<String> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeSet<String>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().display().to_string();
                if !rel.starts_with("heatcorr.sqlite3") {
                    out.insert(rel);
                }
            }
        }
    }
    let mut out = BTreeSet::new();
    walk(dir, dir, &mut out);
    out
}

/// A tenant server with the default model and `retention`; the files it holds at the start.
fn retention_server(retention: Option<Duration>) -> (TestServer, TempDir, BTreeSet<String>) {
    let models = crate::common::shipped_models();
    let data = temp_dir("retention-data");
    let srv = default_model_server(&data, &models, |s| {
        tenant_settings(s);
        s.retention = retention;
    });
    let before = data_files(&data);
    (srv, data, before)
}

/// Upload `bytes` as the acme tenant and wait for its preprocessing to end; its id.
fn upload_as_acme(c: &Client, srv: &TestServer, bytes: Vec<u8>) -> String {
    let r = c
        .post(srv.url("/v1/meshes"))
        .bearer_auth("acme-w")
        .body(bytes)
        .send()
        .unwrap();
    let id = ok_json(r, 201, "Mesh")["id"].as_str().unwrap().to_string();
    let start = Instant::now();
    while c
        .get(srv.url(&format!("/v1/meshes/{id}")))
        .bearer_auth("acme-w")
        .send()
        .unwrap()
        .json::<Value>()
        .unwrap()["status"]
        == "preprocessing"
    {
        assert!(start.elapsed() < Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(25));
    }
    id
}

/// Two acme meshes (a lumpy sphere and a sphere), uploaded and preprocessed.
fn acme_pair(c: &Client, srv: &TestServer) -> (String, String) {
    (
        upload_as_acme(c, srv, off_text(&lumpy(3))),
        upload_as_acme(c, srv, off_text(&heatcorr::mesh::generate::icosphere(3))),
    )
}

/// Another tenant cannot match with a tenant's meshes, nor read its map or visualization.
#[test]
fn a_tenants_correspondence_is_invisible_to_other_tenants() {
    let (srv, _data, _) = retention_server(None);
    let c = client();
    let (s, t) = acme_pair(&c, &srv);
    let corr = |token: &str| {
        c.post(srv.url("/v1/correspondences"))
            .bearer_auth(token)
            .json(&json!({"source": s, "target": t, "refine": "none"}))
            .send()
            .unwrap()
    };
    // another tenant cannot match with acme's meshes, nor read acme's map
    problem(corr("beta-w"), 422);
    let m = ok_json(corr("acme-w"), 200, "Correspondence");
    let id = m["id"].as_str().unwrap();
    for path in [
        format!("/v1/correspondences/{id}"),
        format!("/v1/correspondences/{id}/visualization.glb"),
    ] {
        problem(
            c.get(srv.url(&path)).bearer_auth("beta-w").send().unwrap(),
            404,
        );
        assert_eq!(
            c.get(srv.url(&path))
                .bearer_auth("acme-r")
                .send()
                .unwrap()
                .status(),
            200
        );
    }
    srv.stop();
}

/// DELETE of a correspondence and of its meshes takes every file of each with it; another tenant
/// cannot delete them.
#[test]
fn delete_takes_every_file_of_a_resource() {
    let (srv, data, before) = retention_server(None);
    let c = client();
    let (s, t) = acme_pair(&c, &srv);
    let corr = |token: &str| {
        c.post(srv.url("/v1/correspondences"))
            .bearer_auth(token)
            .json(&json!({"source": s, "target": t, "refine": "none"}))
            .send()
            .unwrap()
    };
    let m = ok_json(corr("acme-w"), 200, "Correspondence");
    let id = m["id"].as_str().unwrap();
    assert!(
        data_files(&data).len() >= before.len() + 5,
        "uploads, shapes, the map"
    );
    // DELETE takes every file of the resource with it
    let del = |path: String| {
        c.delete(srv.url(&path))
            .bearer_auth("acme-w")
            .send()
            .unwrap()
    };
    problem(
        c.delete(srv.url(&format!("/v1/correspondences/{id}")))
            .bearer_auth("beta-w")
            .send()
            .unwrap(),
        404,
    );
    assert_eq!(del(format!("/v1/correspondences/{id}")).status(), 204);
    problem(
        c.get(srv.url(&format!("/v1/correspondences/{id}")))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        404,
    );
    assert_eq!(del(format!("/v1/meshes/{s}")).status(), 204);
    assert_eq!(del(format!("/v1/meshes/{t}")).status(), 204);
    assert_eq!(data_files(&data), before, "what DELETE left behind");
    srv.stop();
}

/// With a retention time, what is older goes, files included, without a request.
#[test]
fn retention_removes_old_resources_with_their_files() {
    let (srv, data, before) = retention_server(Some(Duration::from_secs(3)));
    let c = client();
    let (s, t) = acme_pair(&c, &srv);
    let corr = |token: &str| {
        c.post(srv.url("/v1/correspondences"))
            .bearer_auth(token)
            .json(&json!({"source": s, "target": t, "refine": "none"}))
            .send()
            .unwrap()
    };
    // retention: what is older than its time to live goes, files included, without a request
    let m = ok_json(corr("acme-w"), 200, "Correspondence");
    let id = m["id"].as_str().unwrap().to_string();
    assert_ne!(data_files(&data), before);
    let start = Instant::now();
    while data_files(&data) != before {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "retention left {:?}",
            data_files(&data).difference(&before).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    for path in [
        format!("/v1/meshes/{s}"),
        format!("/v1/meshes/{t}"),
        format!("/v1/correspondences/{id}"),
    ] {
        problem(
            c.get(srv.url(&path)).bearer_auth("root").send().unwrap(),
            404,
        );
    }
    srv.stop();
}

/// A mesh record reports holes and handles in its warnings: a sphere with three holes has three
/// boundary loops, a torus genus 1, a closed sphere neither.
#[test]
fn mesh_records_report_boundary_loops_and_genus() {
    let (data, models) = (temp_dir("topology-data"), temp_dir("topology-models"));
    let srv = TestServer::start(settings(&data, &models));
    let c = client();
    let sphere = heatcorr::mesh::generate::icosphere(3);
    let holed = heatcorr::eval::degrade::degrade(
        &sphere,
        heatcorr::eval::degrade::Degradation::Holes(6.0),
        "topology",
    )
    .unwrap()
    .mesh()
    .clone();
    let torus = heatcorr::mesh::generate::torus(1.0, 0.35, 32, 16);
    let warnings = |m: &heatcorr::mesh::TriMesh| {
        let id = upload_new(&c, &srv, off_text(m));
        let m = wait_mesh(&c, &srv, &id);
        check_schema("Mesh", &m);
        m["warnings"].clone()
    };
    let w = warnings(&holed);
    assert!(
        w.as_array()
            .unwrap()
            .contains(&json!({"kind": "boundary-loops", "count": 3})),
        "{w}"
    );
    assert_eq!(warnings(&torus), json!([{"kind": "genus", "genus": 1}]));
    assert_eq!(warnings(&sphere), json!([]));
    srv.stop();
}
