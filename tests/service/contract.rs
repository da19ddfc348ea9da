//! The API's contract: the OpenAPI document against the router, and every error path as RFC 9457
//! problem+json.

use super::*;

#[test]
fn openapi_describes_exactly_the_router() {
    let spec = spec();
    assert_eq!(spec["openapi"], "3.1.0");
    let mut in_spec = BTreeSet::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            if method == "parameters" {
                continue;
            }
            let responses = op["responses"]
                .as_object()
                .unwrap_or_else(|| panic!("{method} {path} has no responses"));
            for r in responses.values() {
                resolve(&spec, r);
            }
            in_spec.insert((method.clone(), path.clone()));
        }
    }
    let in_router: BTreeSet<(String, String)> = heatcorr::service::routes::route_list()
        .into_iter()
        .collect();
    let missing: Vec<_> = in_router.difference(&in_spec).collect();
    let extra: Vec<_> = in_spec.difference(&in_router).collect();
    assert!(missing.is_empty(), "routes the spec lacks: {missing:?}");
    assert!(extra.is_empty(), "spec paths the router lacks: {extra:?}");
}

/// A server for the error paths: the shipped model (fake weights) as the default and an upload
/// limit of 100 vertices; its data and models directories go when the pair is dropped.
fn error_server() -> (TestServer, (TempDir, TempDir)) {
    let (data, models) = (temp_dir("err-data"), temp_dir("err-models"));
    shipped_model(&models, "shipped-v1");
    let mut s = settings(&data, &models);
    s.max_vertices = 100;
    (TestServer::start(s), (data, models))
}

/// `/healthz` echoes a request id or makes one; `/openapi.yaml` is the spec.
#[test]
fn liveness_answers_with_a_request_id_and_the_spec_is_served() {
    let (srv, _dirs) = error_server();
    let c = client();
    // liveness, request ids, metrics, the spec
    let r = c
        .get(srv.url("/healthz"))
        .header("x-request-id", "abc-123")
        .send()
        .unwrap();
    assert_eq!(r.headers()["x-request-id"], "abc-123");
    ok_json(r, 200, "Health");
    let r = c.get(srv.url("/healthz")).send().unwrap();
    assert_eq!(r.headers()["x-request-id"].len(), 36, "generated uuid");
    let spec_text = c
        .get(srv.url("/openapi.yaml"))
        .send()
        .unwrap()
        .text()
        .unwrap();
    assert!(spec_text.starts_with("openapi: 3.1.0"));
    srv.stop();
}

/// 404 problem+json for an unknown route, unknown ids of every resource, and ids that try to leave
/// the data directory.
#[test]
fn unknown_routes_and_ids_are_404_problem_json() {
    let (srv, _dirs) = error_server();
    let c = client();
    // 404: unknown route, unknown ids, ids that try to leave the data directory
    let p = problem(c.get(srv.url("/v2/nothing")).send().unwrap(), 404);
    assert_eq!(p["instance"], "/v2/nothing");
    problem(
        c.get(srv.url("/v1/meshes/0123456789abcdef"))
            .send()
            .unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/meshes/..%2F..%2Fheatcorr.sqlite3"))
            .send()
            .unwrap(),
        404,
    );
    problem(c.get(srv.url("/v1/meshes/.hidden")).send().unwrap(), 404);
    problem(c.delete(srv.url("/v1/meshes/nope")).send().unwrap(), 404);
    problem(
        c.get(srv.url("/v1/training-jobs/nope")).send().unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/training-jobs/nope/events"))
            .send()
            .unwrap(),
        404,
    );
    problem(
        c.post(srv.url("/v1/training-jobs/nope/cancel"))
            .send()
            .unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/correspondences/nope")).send().unwrap(),
        404,
    );
    problem(
        c.get(srv.url("/v1/correspondences/nope/visualization.glb"))
            .send()
            .unwrap(),
        404,
    );
    problem(c.get(srv.url("/v1/models/nope")).send().unwrap(), 404);
    problem(
        c.post(srv.url("/v1/models/nope/default")).send().unwrap(),
        404,
    );
    problem(c.delete(srv.url("/v1/models/nope")).send().unwrap(), 404);
    srv.stop();
}

/// 405 problem+json with the route's methods in Allow.
#[test]
fn a_wrong_method_is_405_with_allow() {
    let (srv, _dirs) = error_server();
    let c = client();
    // 405 with Allow
    let r = c.delete(srv.url("/healthz")).send().unwrap();
    assert!(r.headers()["allow"].to_str().unwrap().contains("GET"));
    let p = problem(r, 405);
    assert!(p["detail"].as_str().unwrap().contains("DELETE"));
    problem(c.put(srv.url("/v1/meshes")).send().unwrap(), 405);
    srv.stop();
}

/// A body that is not JSON is 415 or 400; a request that does not validate is 422 with the reason.
#[test]
fn bad_json_bodies_are_415_400_or_422() {
    let (srv, _dirs) = error_server();
    let c = client();
    // 415 / 400 / 422 on JSON bodies
    let tj = srv.url("/v1/training-jobs");
    problem(
        c.post(&tj)
            .header("content-type", "text/plain")
            .body("{}")
            .send()
            .unwrap(),
        415,
    );
    problem(
        c.post(&tj)
            .header("content-type", "application/json")
            .body("{not json")
            .send()
            .unwrap(),
        400,
    );
    let p = problem(
        c.post(&tj)
            .json(&json!({"meshes": ["a", "b"]}))
            .send()
            .unwrap(),
        422,
    );
    assert!(p["detail"].as_str().unwrap().contains("iterations"), "{p}");
    let p = problem(c.post(&tj).json(&json!({"meshes": ["a", "b"], "iterations": 10, "schedule": [{"from_iteration": 3, "t": 0.1}]})).send().unwrap(), 422);
    assert!(
        p["detail"].as_str().unwrap().contains("from_iteration 0"),
        "{p}"
    );
    let p = problem(
        c.post(&tj)
            .json(&json!({"meshes": ["aaaa", "bbbb"], "iterations": 10}))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains("unknown mesh 'aaaa'"),
        "{p}"
    );
    let p = problem(
        c.post(&tj)
            .json(&json!({"meshes": ["aaaa", "bbbb"], "iterations": 10, "loss": "geodesic"}))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("unknown mesh"),
        "{p}"
    );
    let cr = srv.url("/v1/correspondences");
    problem(
        c.post(&cr)
            .header("content-type", "text/plain")
            .body("x")
            .send()
            .unwrap(),
        415,
    );
    let p = problem(
        c.post(&cr)
            .json(&json!({"source": "aaaa", "target": "bbbb"}))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("unknown mesh"),
        "{p}"
    );
    problem(
        c.post(&cr)
            .json(&json!({"source": "a", "target": "b", "refine": "icp"}))
            .send()
            .unwrap(),
        422,
    );
    problem(
        c.post(&cr).json(&json!({"source": "a"})).send().unwrap(),
        422,
    );
    srv.stop();
}

/// 413 problem+json for a declared length over the limit (raw and multipart), and for a chunked body
/// that only turns out too long while it is read.
#[test]
fn bodies_over_the_limit_are_413() {
    let (srv, _dirs) = error_server();
    // 413: over the body limit: a declared length (raw and multipart), and a chunked body that only
    // turns out too long while it is read
    for ct in [
        "application/octet-stream",
        "multipart/form-data; boundary=XyZ",
    ] {
        let head = format!("POST /v1/meshes HTTP/1.1\r\nHost: x\r\nContent-Type: {ct}\r\nContent-Length: 100000\r\nConnection: close\r\n\r\n");
        let (status, body) = raw_http(&srv, head.as_bytes());
        assert_eq!(status, 413, "{body}");
        assert!(
            body.contains("application/problem+json") && body.contains("\"status\":413"),
            "{body}"
        );
    }
    let mut chunked = b"POST /v1/meshes HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n".to_vec();
    for _ in 0..70 {
        chunked.extend_from_slice(b"400\r\n");
        chunked.extend_from_slice(&[b'x'; 1024]);
        chunked.extend_from_slice(b"\r\n");
    }
    chunked.extend_from_slice(b"0\r\n\r\n");
    let (status, body) = raw_http(&srv, &chunked);
    assert_eq!(status, 413, "{body}");
    assert!(body.contains("application/problem+json"), "{body}");
    srv.stop();
}

/// An upload that is not a mesh, is empty, has no file part, or has more vertices than the limit
/// (100 here) is 422 with a problem type of its own.
#[test]
fn uploads_that_are_not_meshes_are_422() {
    let (srv, _dirs) = error_server();
    let c = client();
    // uploads: 422 for what is not a mesh, and for more vertices than the limit (100 here)
    let p = problem(
        c.post(srv.url("/v1/meshes"))
            .body("this is not a mesh")
            .send()
            .unwrap(),
        422,
    );
    assert_eq!(p["type"], "urn:heatcorr:problem:mesh-unknown-format");
    let p = problem(
        c.post(srv.url("/v1/meshes"))
            .body(icosphere_off(2))
            .send()
            .unwrap(),
        422,
    );
    assert_eq!(p["type"], "urn:heatcorr:problem:mesh-too-many-vertices");
    assert!(p["detail"].as_str().unwrap().contains("162"), "{p}");
    problem(
        c.post(srv.url("/v1/meshes"))
            .body(Vec::<u8>::new())
            .send()
            .unwrap(),
        422,
    );
    let form = reqwest::blocking::multipart::Form::new().text("nofile", "x");
    problem(
        c.post(srv.url("/v1/meshes"))
            .multipart(form)
            .send()
            .unwrap(),
        422,
    );
    srv.stop();
}

/// The shipped model is the registry's default and cannot be deleted (409).
#[test]
fn the_shipped_default_model_is_listed_and_cannot_be_deleted() {
    let (srv, _dirs) = error_server();
    let c = client();
    // the model registry: shipped model is the default, cannot be deleted
    let list = ok_json(
        c.get(srv.url("/v1/models")).send().unwrap(),
        200,
        "ModelList",
    );
    assert_eq!(list["default"], "shipped-v1");
    let m = ok_json(
        c.get(srv.url("/v1/models/shipped-v1")).send().unwrap(),
        200,
        "Model",
    );
    assert_eq!(m["card"]["name"], "shipped-v1");
    assert_eq!(m["source"], "shipped");
    let p = problem(
        c.delete(srv.url("/v1/models/shipped-v1")).send().unwrap(),
        409,
    );
    assert!(p["detail"].as_str().unwrap().contains("default"));
    srv.stop();
}

/// `/readyz` is 503 while the default model cannot load (here: fake weights).
#[test]
fn readiness_needs_the_default_model_to_load() {
    let (srv, _dirs) = error_server();
    let c = client();
    // readiness: the default model must load, which needs the FM-Net module
    let r = c.get(srv.url("/readyz")).send().unwrap();
    if engine::available(Capability::LoadModel) {
        assert_eq!(r.status(), 503, "fake weights must not load");
    } else {
        let p = problem(r, 503);
        assert!(p["detail"].as_str().unwrap().contains("shipped-v1"), "{p}");
    }
    srv.stop();
}

/// The lists of an empty server are valid against the spec.
#[test]
fn empty_lists_match_the_spec() {
    let (srv, _dirs) = error_server();
    let c = client();
    // lists are valid against the spec
    ok_json(
        c.get(srv.url("/v1/meshes")).send().unwrap(),
        200,
        "MeshList",
    );
    ok_json(
        c.get(srv.url("/v1/training-jobs")).send().unwrap(),
        200,
        "TrainingJobList",
    );
    srv.stop();
}

/// `/metrics` counts requests by route and status, and has the latency histogram and the queue's
/// gauges.
#[test]
fn metrics_count_requests_by_route_and_status() {
    let (srv, _dirs) = error_server();
    let c = client();
    problem(c.get(srv.url("/v1/models/nope")).send().unwrap(), 404);
    problem(c.delete(srv.url("/healthz")).send().unwrap(), 405);
    // metrics count requests by route and status
    let metrics = c.get(srv.url("/metrics")).send().unwrap().text().unwrap();
    assert!(
        metrics.contains("heatcorr_http_requests_total"),
        "{metrics}"
    );
    assert!(metrics.contains("route=\"/v1/models/{id}\""), "{metrics}");
    assert!(metrics.contains("status=\"405\""));
    assert!(metrics.contains("heatcorr_http_request_duration_seconds_bucket"));
    assert!(metrics.contains("heatcorr_queue_depth"));
    assert!(
        metrics.contains("heatcorr_jobs_running_here 0"),
        "{metrics}"
    );
    srv.stop();
}
