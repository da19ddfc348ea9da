//! Who sees what: bearer tokens and their scopes, tenants, paged lists within a tenant, and the
//! viewer page.

use super::*;

#[test]
fn bearer_tokens_guard_every_route_but_liveness() {
    let (data, models) = (temp_dir("auth-data"), temp_dir("auth-models"));
    let mut s = settings(&data, &models);
    s.api_tokens = vec!["s3cret".into()];
    let srv = TestServer::start(s);
    let c = client();
    let r = c
        .post(srv.url("/v1/training-jobs"))
        .json(&json!({}))
        .send()
        .unwrap();
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    problem(r, 401);
    problem(
        c.delete(srv.url("/v1/meshes/x"))
            .bearer_auth("wrong")
            .send()
            .unwrap(),
        401,
    );
    // with the token the request reaches the handler (404: no such mesh)
    problem(
        c.delete(srv.url("/v1/meshes/x"))
            .bearer_auth("s3cret")
            .send()
            .unwrap(),
        404,
    );
    // reads need a token too (scans of people are personal data); liveness does not
    problem(c.get(srv.url("/v1/models")).send().unwrap(), 401);
    ok_json(
        c.get(srv.url("/v1/models"))
            .bearer_auth("s3cret")
            .send()
            .unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(c.get(srv.url("/healthz")).send().unwrap().status(), 200);
    srv.stop();
    std::fs::remove_dir_all(data).ok();
    std::fs::remove_dir_all(models).ok();
}

// ---- hardening regressions (issue 29): each test failed before its fix ----

/// A ready mesh row owned by `tenant` (no shape file: only the submission checks read it).
fn ready_mesh_row_of(srv: &TestServer, id: &str, tenant: &str) {
    ready_mesh_row(srv, id);
    let store = &srv.server.as_ref().unwrap().app().store;
    let mut row = store.get_mesh(id).unwrap().unwrap();
    store.delete_mesh(id).unwrap();
    row.tenant = tenant.into();
    store.insert_mesh_if_absent(&row).unwrap();
    store.finish_mesh(id, Ok((json!([]), json!({})))).unwrap();
}

/// A server with tenants (`tenant_settings`), the counting job runner and the shipped model `plain`;
/// its directories go when the pair is dropped.
fn tenant_server() -> (TestServer, (TempDir, TempDir)) {
    let (data, models) = (temp_dir("tenant-data"), temp_dir("tenant-models"));
    shipped_model(&models, "plain");
    let mut s = settings(&data, &models);
    tenant_settings(&mut s);
    (start_with_counting(s), (data, models))
}

/// `GET path` with `token` as the bearer token, if any.
fn get_as(c: &Client, srv: &TestServer, path: &str, token: Option<&str>) -> Response {
    let r = c.get(srv.url(path));
    match token {
        Some(t) => r.bearer_auth(t),
        None => r,
    }
    .send()
    .unwrap()
}

/// Liveness and readiness are open; every other route needs a token (the scheme case-insensitive),
/// `/metrics` its own or an admin one, and a read token cannot write.
#[test]
fn every_route_but_liveness_needs_a_token_of_the_right_scope() {
    let (srv, _dirs) = tenant_server();
    let c = client();
    let get = |path: &str, token: Option<&str>| get_as(&c, &srv, path, token);
    // liveness and readiness stay open; every other route needs a token, reads included
    assert_eq!(get("/healthz", None).status(), 200);
    // (503 here: the stand-in shipped model does not load; the point is that no token is asked)
    assert_ne!(get("/readyz", None).status(), 401);
    for path in [
        "/v1/meshes",
        "/v1/models",
        "/v1/training-jobs",
        "/openapi.yaml",
        "/metrics",
    ] {
        let r = get(path, None);
        assert_eq!(r.headers()["www-authenticate"], "Bearer", "{path}");
        problem(r, 401);
    }
    // the scheme is case-insensitive (RFC 9110 11.1)
    let r = c
        .get(srv.url("/v1/meshes"))
        .header("authorization", "bearer acme-r")
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    // /metrics: its own token or an admin one
    assert_eq!(get("/metrics", Some("m")).status(), 200);
    assert_eq!(get("/metrics", Some("root")).status(), 200);
    problem(get("/metrics", Some("acme-w")), 403);
    problem(get("/v1/meshes", Some("m")), 401);
    // a read token cannot write
    let p = problem(
        c.post(srv.url("/v1/meshes"))
            .bearer_auth("acme-r")
            .body(icosphere_off(1))
            .send()
            .unwrap(),
        403,
    );
    assert!(p["detail"].as_str().unwrap().contains("write"), "{p}");
    srv.stop();
}

/// One file uploaded by two tenants gives two records, neither visible to the other tenant; an admin
/// sees both.
#[test]
fn a_tenants_meshes_are_invisible_to_other_tenants() {
    let (srv, _dirs) = tenant_server();
    let c = client();
    let get = |path: &str, token: Option<&str>| get_as(&c, &srv, path, token);
    // one file uploaded by two tenants: two records, neither visible to the other
    let upload = |token: &str| {
        let r = c
            .post(srv.url("/v1/meshes"))
            .bearer_auth(token)
            .body(icosphere_off(1))
            .send()
            .unwrap();
        ok_json(r, 201, "Mesh")["id"].as_str().unwrap().to_string()
    };
    let (a, b) = (upload("acme-w"), upload("beta-w"));
    assert_ne!(a, b);
    let ids = |token: &str| -> Vec<String> {
        let v: Value = get("/v1/meshes", Some(token)).json().unwrap();
        v["meshes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m["id"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(ids("acme-r"), vec![a.clone()]);
    assert_eq!(ids("beta-w"), vec![b.clone()]);
    assert_eq!(ids("root").len(), 2);
    problem(get(&format!("/v1/meshes/{b}"), Some("acme-r")), 404);
    problem(
        c.delete(srv.url(&format!("/v1/meshes/{a}")))
            .bearer_auth("beta-w")
            .send()
            .unwrap(),
        404,
    );
    assert_eq!(
        get(&format!("/v1/meshes/{a}"), Some("acme-r")).status(),
        200
    );
    srv.stop();
}

/// Training jobs belong to their tenant, and another tenant's meshes are unknown to a job.
#[test]
fn a_tenants_training_jobs_are_invisible_to_other_tenants() {
    let (srv, _dirs) = tenant_server();
    let c = client();
    let get = |path: &str, token: Option<&str>| get_as(&c, &srv, path, token);
    // training jobs belong to their tenant; another tenant's meshes are unknown to it
    ready_mesh_row_of(&srv, "acme-1", "acme");
    ready_mesh_row_of(&srv, "acme-2", "acme");
    let body = json!({"meshes": ["acme-1", "acme-2"], "loss": "heat", "iterations": 100000,
                      "schedule": [{"from_iteration": 0, "t": 0.1}], "vertices_per_step": 1500,
                      "learning_rate": 0.001, "seed": 1});
    problem(
        c.post(srv.url("/v1/training-jobs"))
            .bearer_auth("beta-w")
            .json(&body)
            .send()
            .unwrap(),
        422,
    );
    let job = ok_json(
        c.post(srv.url("/v1/training-jobs"))
            .bearer_auth("acme-w")
            .json(&body)
            .send()
            .unwrap(),
        202,
        "TrainingJob",
    );
    let jid = job["id"].as_str().unwrap();
    problem(
        get(&format!("/v1/training-jobs/{jid}"), Some("beta-w")),
        404,
    );
    problem(
        get(&format!("/v1/training-jobs/{jid}/events"), Some("beta-w")),
        404,
    );
    problem(
        c.post(srv.url(&format!("/v1/training-jobs/{jid}/cancel")))
            .bearer_auth("beta-w")
            .send()
            .unwrap(),
        404,
    );
    let listed: Value = get("/v1/training-jobs", Some("beta-w")).json().unwrap();
    assert!(listed["jobs"].as_array().unwrap().is_empty(), "{listed}");
    assert_eq!(
        get(&format!("/v1/training-jobs/{jid}"), Some("acme-r")).status(),
        200
    );
    c.post(srv.url(&format!("/v1/training-jobs/{jid}/cancel")))
        .bearer_auth("acme-w")
        .send()
        .unwrap();
    srv.stop();
}

/// Shipped models are read by every tenant and changed by admins only.
#[test]
fn shipped_models_are_read_by_all_and_changed_by_admins_only() {
    let (srv, _dirs) = tenant_server();
    let c = client();
    let get = |path: &str, token: Option<&str>| get_as(&c, &srv, path, token);
    // shipped models: read by all, changed by admins only
    assert_eq!(get("/v1/models/plain", Some("beta-w")).status(), 200);
    problem(
        c.delete(srv.url("/v1/models/plain"))
            .bearer_auth("acme-w")
            .send()
            .unwrap(),
        403,
    );
    problem(
        c.post(srv.url("/v1/models/plain/default"))
            .bearer_auth("acme-w")
            .send()
            .unwrap(),
        403,
    );
    assert_eq!(
        c.post(srv.url("/v1/models/plain/default"))
            .bearer_auth("root")
            .send()
            .unwrap()
            .status(),
        200
    );
    srv.stop();
}

/// Every page of a list route for `token`, `limit` rows a page, following `next_cursor` to its end:
/// the ids in order, each page checked against `schema`.
fn all_pages(
    c: &Client,
    srv: &TestServer,
    path: &str,
    field: &str,
    schema: &str,
    token: &str,
    limit: usize,
) -> Vec<String> {
    let (mut ids, mut cursor) = (Vec::new(), None::<String>);
    for _ in 0..100 {
        let mut url = format!("{path}?limit={limit}");
        if let Some(cur) = &cursor {
            url.push_str(&format!("&cursor={cur}"));
        }
        let v = ok_json(
            c.get(srv.url(&url)).bearer_auth(token).send().unwrap(),
            200,
            schema,
        );
        let rows = v[field].as_array().unwrap();
        assert!(rows.len() <= limit, "{url}: {v}");
        ids.extend(rows.iter().map(|r| r["id"].as_str().unwrap().to_string()));
        match v["next_cursor"].as_str() {
            Some(next) => {
                assert_eq!(rows.len(), limit, "a page before the last is full: {v}");
                // opaque, and naming no other tenant's rows
                assert!(!next.contains("beta") && !next.contains("acme"), "{next}");
                cursor = Some(next.to_string());
            }
            None => {
                assert!(v["next_cursor"].is_null(), "{v}");
                return ids;
            }
        }
    }
    panic!("{path}: more than 100 pages");
}

/// The acme tenant's rows of a paged server, each list in creation order.
struct AcmeRows {
    meshes: Vec<String>,
    jobs: Vec<String>,
    models: Vec<String>,
}

/// A tenant server with seven meshes, jobs and models of each of two tenants, interleaved, some
/// within one millisecond (the order breaks ties by id).
fn paged_server() -> (TestServer, (TempDir, TempDir), AcmeRows) {
    let (data, models) = (temp_dir("page-data"), temp_dir("page-models"));
    shipped_model(&models, "plain");
    let mut s = settings(&data, &models);
    tenant_settings(&mut s);
    let srv = start_with_counting(s);
    let store = &srv.server.as_ref().unwrap().app().store;
    let (mut acme_meshes, mut acme_jobs, mut acme_models) = (vec![], vec![], vec![]);
    for i in 0..7 {
        let (a, b) = (format!("acme-m{i}"), format!("beta-m{i}"));
        ready_mesh_row_of(&srv, &a, "acme");
        ready_mesh_row_of(&srv, &b, "beta");
        acme_meshes.push(a);
        for tenant in ["acme", "beta"] {
            let id = format!("{tenant}-j{i}");
            let spec = json!({"meshes": ["acme-m0", "acme-m0"], "loss": "heat", "iterations": 100,
                              "schedule": [{"from_iteration": 0, "t": 0.1}],
                              "vertices_per_step": 1500, "learning_rate": 0.001, "seed": 1});
            let job = heatcorr::service::store::NewJob {
                id: &id,
                kind: "training",
                spec: &spec,
                iterations: 100,
                tenant,
                model_name: None,
            };
            store.enqueue(&job, 1000).unwrap();
            let model = heatcorr::service::store::ModelRow {
                id: format!("{tenant}-model{i}"),
                card: json!({"name": format!("{tenant}-model{i}")}),
                dir: format!("models/{tenant}-model{i}"),
                source: "trained".into(),
                job: Some(id.clone()),
                is_default: false,
                created_at: heatcorr::service::store::now_rfc3339(),
                tenant: tenant.into(),
            };
            assert!(store.insert_model(&model).unwrap());
            if tenant == "acme" {
                acme_jobs.push(id);
                acme_models.push(model.id);
            }
        }
    }
    let rows = AcmeRows {
        meshes: acme_meshes,
        jobs: acme_jobs,
        models: acme_models,
    };
    (srv, (data, models), rows)
}

/// Every list pages by limit and cursor through the tenant's rows in creation order, the shipped
/// models first; an admin pages through both tenants the same way.
#[test]
fn lists_page_through_the_tenants_rows_in_creation_order() {
    let (srv, _dirs, acme) = paged_server();
    let c = client();
    // one page: every row of the tenant in creation order, next_cursor null
    let one = ok_json(
        c.get(srv.url("/v1/meshes"))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        200,
        "MeshList",
    );
    let ids: Vec<&str> = one["meshes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, acme.meshes, "{one}");
    assert!(one["next_cursor"].is_null());
    for limit in [1, 2, 3, 7, 1000] {
        assert_eq!(
            all_pages(
                &c,
                &srv,
                "/v1/meshes",
                "meshes",
                "MeshList",
                "acme-r",
                limit
            ),
            acme.meshes,
            "limit {limit}"
        );
        assert_eq!(
            all_pages(
                &c,
                &srv,
                "/v1/training-jobs",
                "jobs",
                "TrainingJobList",
                "acme-r",
                limit
            ),
            acme.jobs,
            "limit {limit}"
        );
        // the shipped models are everyone's: first (created before), then acme's
        let m = all_pages(
            &c,
            &srv,
            "/v1/models",
            "models",
            "ModelList",
            "acme-r",
            limit,
        );
        assert_eq!(m[0], "plain", "{m:?}");
        assert_eq!(m[1..], acme.models[..], "limit {limit}");
    }
    // the admin sees both tenants, paged the same way
    assert_eq!(
        all_pages(&c, &srv, "/v1/meshes", "meshes", "MeshList", "root", 4).len(),
        14
    );
    srv.stop();
}

/// A row deleted between two pages neither repeats nor skips the others.
#[test]
fn a_row_deleted_between_two_pages_neither_repeats_nor_skips_others() {
    let (srv, _dirs, _) = paged_server();
    let c = client();
    let store = &srv.server.as_ref().unwrap().app().store;
    let first = ok_json(
        c.get(srv.url("/v1/meshes?limit=3"))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        200,
        "MeshList",
    );
    let cur = first["next_cursor"].as_str().unwrap().to_string();
    store.delete_mesh("acme-m2").unwrap();
    store.delete_mesh("acme-m3").unwrap();
    let second = ok_json(
        c.get(srv.url(&format!("/v1/meshes?limit=3&cursor={cur}")))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        200,
        "MeshList",
    );
    let ids: Vec<&str> = second["meshes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["acme-m4", "acme-m5", "acme-m6"], "{second}");
    assert!(second["next_cursor"].is_null());
    srv.stop();
}

/// A bad limit is a 422 naming the parameter; so is a cursor of another list, or no cursor at all,
/// rather than being read as a position.
#[test]
fn bad_limits_and_cursors_are_422_naming_the_parameter() {
    let (srv, _dirs, _) = paged_server();
    let c = client();
    let first = ok_json(
        c.get(srv.url("/v1/meshes?limit=3"))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        200,
        "MeshList",
    );
    let cur = first["next_cursor"].as_str().unwrap().to_string();
    for q in ["limit=0", "limit=1001", "limit=ten", "limit=-3", "limit="] {
        for path in ["/v1/meshes", "/v1/training-jobs", "/v1/models"] {
            let p = problem(
                c.get(srv.url(&format!("{path}?{q}")))
                    .bearer_auth("acme-r")
                    .send()
                    .unwrap(),
                422,
            );
            assert_eq!(p["parameter"], "limit", "{path}?{q}: {p}");
        }
    }
    // a cursor of another list, or no cursor at all, is refused rather than read as a position
    for bad in [cur.as_str(), "garbage", "eyJ4Ijp9"] {
        let p = problem(
            c.get(srv.url(&format!("/v1/training-jobs?cursor={bad}")))
                .bearer_auth("acme-r")
                .send()
                .unwrap(),
            422,
        );
        assert_eq!(p["parameter"], "cursor", "{p}");
    }
    srv.stop();
}

/// The `{"meshes": [...]}` block of a viewer page, and one base64 f32 array of it decoded.
fn viewer_data(html: &str) -> Value {
    let tag = r#"<script type="application/json" id="heatcorr-data">"#;
    let start = html.find(tag).expect("a data block") + tag.len();
    let end = start + html[start..].find("</script>").unwrap();
    serde_json::from_str(&html[start..end]).unwrap()
}

fn viewer_f32s(v: &Value) -> Vec<f32> {
    use base64::Engine as _;
    base64::engine::general_purpose::STANDARD
        .decode(v.as_str().unwrap())
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn the_viewer_page_carries_the_scene_for_its_tenant_only() {
    let models = crate::common::shipped_models();
    let data = temp_dir("viewer-data");
    let srv = default_model_server(&data, &models, tenant_settings);
    let c = client();
    let upload = |bytes: Vec<u8>| {
        let r = c
            .post(srv.url("/v1/meshes"))
            .bearer_auth("acme-w")
            .body(bytes)
            .send()
            .unwrap();
        ok_json(r, 201, "Mesh")["id"].as_str().unwrap().to_string()
    };
    let (src, tgt) = (lumpy(2), heatcorr::mesh::generate::icosphere(3));
    let (s, t) = (upload(off_text(&src)), upload(off_text(&tgt)));
    let start = Instant::now();
    let m = loop {
        let r = c
            .post(srv.url("/v1/correspondences"))
            .bearer_auth("acme-w")
            .json(&json!({"source": s, "target": t, "refine": "none"}))
            .send()
            .unwrap();
        if r.status() == 409 {
            // a mesh is still preprocessing
            assert!(start.elapsed() < Duration::from_secs(60));
            std::thread::sleep(Duration::from_millis(50));
            continue;
        }
        break ok_json(r, 200, "Correspondence");
    };
    let id = m["id"].as_str().unwrap();
    let map: Vec<usize> = m["map"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let path = format!("/v1/correspondences/{id}/view");
    let r = c.get(srv.url(&path)).bearer_auth("acme-r").send().unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "text/html; charset=utf-8");
    assert!(r.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .contains("connect-src 'none'"));
    let html = r.text().unwrap();
    assert!(html.starts_with("<!DOCTYPE html>"));
    assert!(html.contains(r#"<script type="importmap">"#));
    let scene = viewer_data(&html);
    let (sm, tm) = (&scene["meshes"][0], &scene["meshes"][1]);
    assert_eq!(sm["vertices"], src.n_vertices());
    assert_eq!(tm["vertices"], tgt.n_vertices());
    assert_eq!(tm["faces"], tgt.faces.len());
    // the source's first vertex where it was uploaded (the target is shifted beside it)
    let sp = viewer_f32s(&sm["positions"]);
    assert_eq!(sp.len(), 3 * src.n_vertices());
    assert!((sp[0] as f64 - src.positions[0][0]).abs() < 1e-6);
    // source vertex i wears the colour of target vertex map[i]
    let (sc, tc) = (viewer_f32s(&sm["colors"]), viewer_f32s(&tm["colors"]));
    for (i, &j) in map.iter().enumerate() {
        assert_eq!(sc[3 * i..3 * i + 3], tc[3 * j..3 * j + 3], "vertex {i}");
    }
    // the colours vary over the target (a smooth function of position, not one flat colour)
    assert!(tc.chunks(3).any(|c| c != &tc[..3]));
    // another tenant: not found, as problem+json; no token: 401
    problem(
        c.get(srv.url(&path)).bearer_auth("beta-w").send().unwrap(),
        404,
    );
    problem(c.get(srv.url(&path)).send().unwrap(), 401);
    problem(
        c.get(srv.url("/v1/correspondences/nope/view"))
            .bearer_auth("acme-r")
            .send()
            .unwrap(),
        404,
    );
}
