//! Correspondences from a trained model: the map's formats and content negotiation, synchronous and
//! asynchronous requests, partial sources, the feature cache and the inference precision.

use super::*;

/// `POST /v1/correspondences` with a JSON body, expecting 200 and a `Correspondence`.
fn post_correspondence(c: &Client, srv: &TestServer, body: &Value) -> Value {
    ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(body)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    )
}

/// Poll an asynchronous correspondence at `loc` until it succeeds or fails (at most 120 s).
fn poll_correspondence(c: &Client, srv: &TestServer, loc: &str) -> Value {
    let start = Instant::now();
    loop {
        let v: Value = c.get(srv.url(loc)).send().unwrap().json().unwrap();
        if v["status"] == "succeeded" || v["status"] == "failed" {
            return v;
        }
        assert!(start.elapsed() < Duration::from_secs(120));
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The trained model serves: the permuted copy is matched against its ground truth (smooth shapes
/// without local detail give a singular A A^T at full resolution: 422 mesh-degenerate-features), the
/// .npy answer, the GLB, the multipart one-shot, 503 when all slots are busy, 202 over the budget.
#[test]
fn trained_model_serves_correspondences_npy_glb_multipart_busy_and_async() {
    let f = train_flow();
    let (first, exact) = the_trained_model_maps_a_permuted_copy(&f);
    the_feature_cache_serves_the_same_map_without_the_network(&f, &first);
    the_orientation_aware_solve_is_echoed_and_its_weight_checked(&f, &first);
    the_cached_path_gives_the_uncached_map_bit_for_bit(&f, &first);
    let (zoom, zexact) = refinements_recover_the_permutation(&f);
    eprintln!(
        "[{:.1}s] correspondences: exact {exact:.3} (none), {zexact:.3} (zoomout)",
        f.t0.elapsed().as_secs_f64()
    );
    let map = map_of(&first);
    npy_glb_and_multipart_carry_the_same_map(&f, &map, &zoom);
    busy_slots_answer_503_with_retry_after(&f);
    eprintln!(
        "[{:.1}s] npy, glb, multipart, busy done",
        f.t0.elapsed().as_secs_f64()
    );
    a_pair_over_the_synchronous_budget_runs_as_a_job(&f);
    deleting_a_mesh_drops_its_cached_features(&f, &map);
    f.srv.stop();
}

/// The trained model maps the source onto its permuted copy (the ground truth): the answer, and its
/// fraction of exactly matched vertices.
fn the_trained_model_maps_a_permuted_copy(f: &Flow) -> (Value, f64) {
    let (srv, c) = (&f.srv, &f.c);
    let (n, perm) = (f.n, &f.perm);
    // a correspondence with the trained model, against the ground truth
    let req = json!({"source": f.sid, "target": f.tid, "refine": "none"});
    let r = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    let map: Vec<u32> = r["map"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(map.len(), n);
    assert_eq!(r["source_vertices"], n);
    assert_eq!(r["model"], "flow-model");
    let exact = map.iter().zip(perm).filter(|(a, b)| a == b).count() as f64 / n as f64;
    assert!(exact > 0.9, "fraction of exactly matched vertices {exact}");
    (r, exact)
}

/// The first request ran the network, the same request again does not (a feature-cache hit) and
/// gives the same answer.
fn the_feature_cache_serves_the_same_map_without_the_network(f: &Flow, r: &Value) {
    let (srv, c) = (&f.srv, &f.c);
    let req = json!({"source": f.sid, "target": f.tid, "refine": "none"});
    // the learned-feature cache: the first request ran the network, the same request again does not,
    // and gives the same answer
    assert_eq!(r["feature_cache"], "miss", "{}", r["timings_ms"]);
    let again = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(again["feature_cache"], "hit");
    assert_eq!(again["map"], r["map"], "a cache hit gives the same map");
    assert_eq!(again["confidence"], r["confidence"]);
    let network = |v: &Value| v["timings_ms"]["network"].as_f64().unwrap();
    assert!(
        network(&again) < 0.25 * network(r).max(0.4),
        "no network on a hit: {} ms vs {} ms",
        network(&again),
        network(r)
    );
    for field in [
        "load_model",
        "load_shapes",
        "fmap",
        "point_map",
        "lift",
        "total",
    ] {
        assert!(
            again["timings_ms"][field].as_f64().is_some(),
            "timings_ms.{field}"
        );
    }
}

/// The orientation-aware solve: its weight echoed, a map of every vertex from the cached features;
/// a weight out of range is a 422 problem.
fn the_orientation_aware_solve_is_echoed_and_its_weight_checked(f: &Flow, r: &Value) {
    let (srv, c) = (&f.srv, &f.c);
    let (sid, tid, n) = (&f.sid, &f.tid, f.n);
    // the orientation-aware solve: echoed, a map of every vertex from the cached features; a weight
    // out of range is a 422 problem
    let oriented = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(
                &json!({"source": sid, "target": tid, "refine": "none", "fmap_orientation": 10.0}),
            )
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(oriented["fmap_orientation"], 10.0);
    assert_eq!(r["fmap_orientation"], 0.0);
    assert_eq!(oriented["map"].as_array().unwrap().len(), n);
    assert_eq!(oriented["feature_cache"], "hit");
    for bad in [json!(-1.0), json!(1e9), json!("ten")] {
        let p = problem(
            c.post(srv.url("/v1/correspondences"))
                .json(&json!({"source": sid, "target": tid, "fmap_orientation": bad}))
                .send()
                .unwrap(),
            422,
        );
        assert!(
            p["detail"]
                .as_str()
                .unwrap_or_default()
                .contains("fmap_orientation"),
            "{p}"
        );
    }
}

/// The same map as the uncached path (the network on both shapes, the model and shapes from disk),
/// and the functional map from cached features bit for bit the network's.
fn the_cached_path_gives_the_uncached_map_bit_for_bit(f: &Flow, r: &Value) {
    let (data, sid, tid) = (&f.dirs.0, &f.sid, &f.tid);
    let shape = |id: &str| stored(data, &format!("shapes/{id}.shape"));
    let direct = engine::correspond(
        &stored_model(data, "flow-model"),
        &shape(sid),
        &shape(tid),
        &engine::MatchOptions {
            refine: "none".into(),
            reverse: false,
            fmap_orientation: None,
            partial_source: None,
            cancel: Default::default(),
        },
    )
    .unwrap();
    assert_eq!(json!(direct.map), r["map"], "cached == uncached");
    // f32 values through JSON text: serde_json's parser may be 1 ulp off in f64, never in f32
    let conf: Vec<f32> = r["confidence"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(direct.confidence, conf);
    // and the functional map from cached features is bit for bit the network's C as
    // `fmnet::infer::functional_map` computes it
    let model = heatcorr::fmnet::load_model(&stored_model(data, "flow-model")).unwrap();
    let (x, y) = (
        heatcorr::shape::Shape::from_bytes(&shape(sid)).unwrap(),
        heatcorr::shape::Shape::from_bytes(&shape(tid)).unwrap(),
    );
    let c_direct = heatcorr::fmnet::infer::functional_map(&model, &x, &y).unwrap();
    let (fx, fy) = (
        heatcorr::correspond::spectral_features(&model, &x).unwrap(),
        heatcorr::correspond::spectral_features(&model, &y).unwrap(),
    );
    assert_eq!(fx.coefficients.nrows(), model.k);
    let lambda = model.fmap_lambda();
    let reg = (lambda > 0.0).then_some(heatcorr::fmnet::fmap_layer::LaplacianReg {
        lambda,
        evals_x: &fx.evals,
        evals_y: &fy.evals,
    });
    let c_cached = heatcorr::fmnet::fmap_layer::functional_map_host(
        fx.coefficients.as_ref(),
        fy.coefficients.as_ref(),
        reg,
    )
    .unwrap()
    .c;
    assert_eq!((&c_direct - &c_cached).norm_max(), 0.0);
}

/// ZoomOut and `zoomout-select` recover the permutation; the selection keeps the best-oriented
/// start. The ZoomOut answer, and its fraction exact.
fn refinements_recover_the_permutation(f: &Flow) -> (Value, f64) {
    let (srv, c) = (&f.srv, &f.c);
    let (sid, tid, n, perm) = (&f.sid, &f.tid, f.n, &f.perm);
    // a refined correspondence and its fraction of exactly matched vertices
    let refined = |refine: &str| -> (Value, f64) {
        let r = ok_json(
            c.post(srv.url("/v1/correspondences"))
                .json(&json!({"source": sid, "target": tid, "refine": refine}))
                .send()
                .unwrap(),
            200,
            "Correspondence",
        );
        let map = r["map"].as_array().unwrap();
        let exact = map
            .iter()
            .zip(perm)
            .filter(|(a, &b)| a.as_u64() == Some(b as u64))
            .count() as f64
            / n as f64;
        (r, exact)
    };
    let (zoom, zexact) = refined("zoomout");
    assert!(zexact > 0.9, "zoomout: fraction exact {zexact}");
    // ZoomOut from the network's map, the SHOT map and the learned-feature map, the best-oriented
    // answer: on a permuted copy every start finds the permutation, so every answer keeps orientation
    let (sel, sexact) = refined("zoomout-select");
    assert!(sexact > 0.9, "zoomout-select: fraction exact {sexact}");
    assert_eq!(sel["refine"], "zoomout-select");
    let selection = &sel["selection"];
    let starts = ["network", "descriptors", "features"];
    let scores: Vec<f64> = starts
        .iter()
        .map(|start| selection[start]["score"].as_f64().unwrap())
        .collect();
    for (start, score) in starts.iter().zip(&scores) {
        assert!(*score > 0.8, "{start} start: orientation score {score}");
    }
    // the better of the SHOT and feature starts (SHOT's on ties) if it beats the network's score
    // by more than the margin, else the network's
    let margin = selection["margin"].as_f64().unwrap();
    assert_eq!(margin, heatcorr::correspond::SELECT_MARGIN);
    let other = if scores[2] > scores[1] { 2 } else { 1 };
    let best = if scores[other] > scores[0] + margin {
        other
    } else {
        0
    };
    assert_eq!(selection["chosen"], starts[best], "{selection}");
    assert!(zoom["selection"].is_null());
    (zoom, zexact)
}

/// `.npy` by Accept and a multipart one-shot with the files give the same map; the visualization is
/// a glTF with two meshes.
fn npy_glb_and_multipart_carry_the_same_map(f: &Flow, map: &[u32], zoom: &Value) {
    let (srv, c) = (&f.srv, &f.c);
    let req = json!({"source": f.sid, "target": f.tid, "refine": "none"});
    // .npy by Accept: the same map
    let r = c
        .post(srv.url("/v1/correspondences"))
        .header("accept", "application/x-npy")
        .json(&req)
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/x-npy");
    let npy = r.bytes().unwrap();
    assert_eq!(&npy[..6], b"\x93NUMPY");
    let hl = u16::from_le_bytes([npy[8], npy[9]]) as usize;
    let values: Vec<u32> = npy[10 + hl..]
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(values, map);

    // the visualization parses as glTF with two meshes
    let cid = zoom["id"].as_str().unwrap();
    let r = c
        .get(srv.url(&format!("/v1/correspondences/{cid}/visualization.glb")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    let glb = r.bytes().unwrap();
    let g = gltf::Gltf::from_slice(&glb).expect("a valid GLB");
    assert_eq!(g.meshes().count(), 2);

    // multipart one-shot with the files themselves
    let form = reqwest::blocking::multipart::Form::new()
        .part(
            "source",
            reqwest::blocking::multipart::Part::bytes(off_text(&f.src)).file_name("s.off"),
        )
        .part(
            "target",
            reqwest::blocking::multipart::Part::bytes(off_text(&f.tgt)).file_name("t.off"),
        )
        .text("refine", "none");
    let r = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .multipart(form)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(r["map"], json!(map));
}

/// With every correspondence slot busy, a request is 503 with Retry-After after the bounded wait.
fn busy_slots_answer_503_with_retry_after(f: &Flow) {
    let (srv, c) = (&f.srv, &f.c);
    let req = json!({"source": f.sid, "target": f.tid, "refine": "none"});
    // all correspondence slots busy: 503 with Retry-After after the bounded wait
    let permit = srv
        .rt
        .block_on(
            srv.server
                .as_ref()
                .unwrap()
                .app()
                .match_slots
                .clone()
                .acquire_owned(),
        )
        .unwrap();
    let r = c
        .post(srv.url("/v1/correspondences"))
        .json(&req)
        .send()
        .unwrap();
    assert!(r.headers().contains_key("retry-after"));
    problem(r, 503);
    drop(permit);
}

/// A pair over the synchronous budget is 202 and a job to poll, which ends with the map.
fn a_pair_over_the_synchronous_budget_runs_as_a_job(f: &Flow) {
    let (srv, c) = (&f.srv, &f.c);
    let upload = |bytes: Vec<u8>| upload_new(c, srv, bytes);
    // over the synchronous budget: 202 and a job to poll
    let big = lumpy(4);
    let (bs, bt) = (
        upload(off_text(&big)),
        upload(off_text(&heatcorr::mesh::generate::rigid(
            &big,
            [0.1, 0.2, 0.3],
            [0.0; 3],
        ))),
    );
    let r = c
        .post(srv.url("/v1/correspondences"))
        .json(&json!({"source": bs, "target": bt}))
        .send()
        .unwrap();
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let j = ok_json(r, 202, "CorrespondenceJob");
    assert_eq!(j["status"], "queued");
    let done = poll_correspondence(c, srv, &loc);
    check_schema("Correspondence", &done);
    assert_eq!(done["map"].as_array().unwrap().len(), big.n_vertices());
}

/// Deleting a mesh drops its cached features; the same file uploaded again has the same id, and its
/// features are computed afresh (a miss) into the same map.
fn deleting_a_mesh_drops_its_cached_features(f: &Flow, map: &[u32]) {
    let (srv, c) = (&f.srv, &f.c);
    let req = json!({"source": f.sid, "target": f.tid, "refine": "none"});
    let (sid, tid) = (&f.sid, &f.tid);
    let upload = |bytes: Vec<u8>| upload_new(c, srv, bytes);
    // deleting a mesh drops its cached features; the same file uploaded again has the same id, and its
    // features are computed afresh (a miss) into the same map
    let cache = srv.server.as_ref().unwrap().app().match_cache.clone();
    assert!(cache.features(sid, "flow-model").is_some());
    assert!(cache.shape(sid).is_some());
    let r = c
        .delete(srv.url(&format!("/v1/meshes/{sid}")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 204);
    assert!(cache.features(sid, "flow-model").is_none(), "invalidated");
    assert!(cache.shape(sid).is_none(), "invalidated");
    assert!(cache.features(tid, "flow-model").is_some(), "others kept");
    let sid2 = upload(off_text(&f.src));
    assert_eq!(&sid2, sid, "content-addressed ids");
    let fresh = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(fresh["feature_cache"], "miss");
    assert_eq!(fresh["map"], json!(map));
}

/// What the library computes for a part `part_bytes` of the mesh `whole_id` with the flow's model:
/// the part preprocessed at the whole's area with the part's own shape's parameters, the pullback's
/// map (refine none), the reference for the service's partial sources.
fn library_partial_map(data: &Path, part_id: &str, part_bytes: &[u8], whole_id: &str) -> Vec<u32> {
    use heatcorr::shape::Shape;
    let shape = |id: &str| Shape::from_bytes(&stored(data, &format!("shapes/{id}.shape"))).unwrap();
    let (own, whole) = (shape(part_id), shape(whole_id));
    let (part, _) = heatcorr::pipeline::preprocess_at_area(
        part_bytes,
        Some(Format::Off),
        &own.params,
        &heatcorr::mesh::io::ReadOptions::default(),
        Some(whole.normalisation.scale.powi(-2)),
    )
    .unwrap();
    assert_ne!(
        part.normalisation.scale, own.normalisation.scale,
        "the part's own unit area is not the whole's"
    );
    let model = heatcorr::fmnet::load_model(&stored_model(data, "flow-model")).unwrap();
    let opts = heatcorr::correspond::CorrespondOptions {
        partial_source: true,
        ..Default::default()
    };
    heatcorr::correspond::correspond(&model, &part, &whole, &opts)
        .unwrap()
        .map
}

fn map_of(v: &Value) -> Vec<u32> {
    v["map"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i.as_u64().unwrap() as u32)
        .collect()
}

/// `partial_source`: a part cut from the flow's source (20 % of its area removed), uploaded as a
/// mesh of its own, is matched into the permuted whole. The answer is the library's (the part
/// preprocessed again at the whole's area, the pullback solved), one target vertex per part vertex;
/// the part's shape and features are cached per pair and dropped with either mesh; multipart takes
/// the field; the reverse direction is refused; over the synchronous budget the job gives the
/// library's answer too.
#[test]
fn a_partial_source_is_matched_into_the_whole_at_the_wholes_scale() {
    let Flow {
        srv,
        c,
        tid,
        src,
        dirs: (data, models),
        ..
    } = train_flow();
    let upload = |bytes: Vec<u8>| upload_new(&c, &srv, bytes);
    let cut = heatcorr::mesh::cut::cut_geodesic_ball(&src, 17, 0.2).unwrap();
    let part_bytes = off_text(&cut.mesh);
    let pid = upload(part_bytes.clone());
    let req = json!({"source": pid, "target": tid, "refine": "none", "partial_source": true});
    let r = post_correspondence(&c, &srv, &req);
    assert_eq!(r["partial_source"], true);
    assert_eq!(r["source_vertices"], cut.mesh.n_vertices());
    let map = map_of(&r);
    assert_eq!(map.len(), cut.mesh.n_vertices());
    assert_eq!(map, library_partial_map(&data, &pid, &part_bytes, &tid));
    assert!(r["timings_ms"]["preprocess_partial"].as_f64().unwrap() > 0.0);
    // without the flag the part is preprocessed at its own unit area: another shape, another map
    let plain = post_correspondence(
        &c,
        &srv,
        &json!({"source": pid, "target": tid, "refine": "none"}),
    );
    assert_eq!(plain["partial_source"], false);
    assert_eq!(map_of(&plain).len(), map.len());
    assert_ne!(plain["map"], r["map"]);
    // the same request again: the part's shape and features from the cache
    let cache = srv.server.as_ref().unwrap().app().match_cache.clone();
    let key = heatcorr::service::cache::partial_key(&pid, &tid);
    assert!(cache.shape(&key).is_some() && cache.features(&key, "flow-model").is_some());
    let again = post_correspondence(&c, &srv, &req);
    assert_eq!(again["feature_cache"], "hit");
    assert_eq!(again["map"], r["map"]);
    // multipart: the field as text, the same map; a bad value is a 422
    let form = |flag: &str| {
        reqwest::blocking::multipart::Form::new()
            .part(
                "source",
                reqwest::blocking::multipart::Part::bytes(part_bytes.clone()).file_name("p.off"),
            )
            .part(
                "target",
                reqwest::blocking::multipart::Part::bytes(stored(&data, &format!("uploads/{tid}")))
                    .file_name("t.off"),
            )
            .text("refine", "none")
            .text("partial_source", flag.to_string())
    };
    let m = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .multipart(form("true"))
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(m["map"], r["map"]);
    let p = problem(
        c.post(srv.url("/v1/correspondences"))
            .multipart(form("yes"))
            .send()
            .unwrap(),
        422,
    );
    assert!(
        p["detail"].as_str().unwrap().contains("partial_source"),
        "{p}"
    );
    // the whole has no map into a part of it
    let p = problem(
        c.post(srv.url("/v1/correspondences"))
            .json(
                &json!({"source": pid, "target": tid, "partial_source": true,
                          "direction": "target-to-source"}),
            )
            .send()
            .unwrap(),
        422,
    );
    assert!(p["detail"].as_str().unwrap().contains("direction"), "{p}");
    // deleting the whole drops the pair's cached part
    let r = c
        .delete(srv.url(&format!("/v1/meshes/{tid}")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 204);
    assert!(cache.shape(&key).is_none() && cache.features(&key, "flow-model").is_none());

    a_large_partial_pair_runs_as_a_job(&c, &srv, &data);
    srv.stop();
    drop((data, models));
}

/// A partial pair over the synchronous budget (2000 vertices) runs as a job, with the library's
/// answer.
fn a_large_partial_pair_runs_as_a_job(c: &Client, srv: &TestServer, data: &Path) {
    let big = lumpy(4);
    let big_part = heatcorr::mesh::cut::cut_geodesic_ball(&big, 5, 0.2).unwrap();
    let big_part_bytes = off_text(&big_part.mesh);
    let whole = heatcorr::mesh::generate::rigid(&big, [0.1, 0.2, 0.3], [0.0; 3]);
    let (bp, bw) = (
        upload_new(c, srv, big_part_bytes.clone()),
        upload_new(c, srv, off_text(&whole)),
    );
    let r = c
        .post(srv.url("/v1/correspondences"))
        .json(&json!({"source": bp, "target": bw, "refine": "none", "partial_source": true}))
        .send()
        .unwrap();
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    ok_json(r, 202, "CorrespondenceJob");
    let done = poll_correspondence(c, srv, &loc);
    check_schema("Correspondence", &done);
    assert_eq!(done["partial_source"], true, "{done}");
    assert_eq!(
        map_of(&done),
        library_partial_map(data, &bp, &big_part_bytes, &bw)
    );
}

/// Simultaneous cache misses: N concurrent correspondence requests between the same two cold meshes,
/// every other one in the opposite direction (so requests want the two shapes' features in opposite
/// orders while each computes its two side by side), run the network once per mesh (the cache's
/// computation counter), all in one direction get the same map, and each says `miss` (it computed
/// one of the two) or `shared` (it waited for a concurrent computation).
#[test]
fn concurrent_cache_misses_compute_the_features_once() {
    let models = crate::common::shipped_models();
    const N: usize = 4;
    let data = temp_dir("singleflight-data");
    let srv = default_model_server(&data, &models, |s| {
        s.max_concurrent_matches = N;
        s.match_wait = Duration::from_secs(60);
    });
    let c = client();
    let (ma, mb, _) = upload_lumpy_and_bent(&c, &srv);
    let cache = srv.server.as_ref().unwrap().app().match_cache.clone();
    assert_eq!(cache.feature_computations(), 0, "a cold cache");
    let req = json!({"source": ma, "target": mb, "refine": "none"});
    let reversed = json!({"source": mb, "target": ma, "refine": "none"});
    let barrier = std::sync::Barrier::new(N);
    let answers: Vec<Value> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..N)
            .map(|i| {
                let (c, req, barrier, url) = (
                    c.clone(),
                    if i % 2 == 0 { &req } else { &reversed }.clone(),
                    &barrier,
                    srv.url("/v1/correspondences"),
                );
                scope.spawn(move || {
                    barrier.wait();
                    ok_json(
                        c.post(url).json(&req).send().unwrap(),
                        200,
                        "Correspondence",
                    )
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let kinds: Vec<&str> = answers
        .iter()
        .map(|a| a["feature_cache"].as_str().unwrap())
        .collect();
    eprintln!("feature_cache of {N} concurrent requests: {kinds:?}");
    assert_eq!(
        cache.feature_computations(),
        2,
        "the network ran once per mesh, not once per request: {kinds:?}"
    );
    let misses = kinds.iter().filter(|k| **k == "miss").count();
    assert!((1..=2).contains(&misses), "{kinds:?}");
    assert!(
        kinds.iter().all(|k| *k == "miss" || *k == "shared"),
        "{kinds:?}"
    );
    for (i, a) in answers.iter().enumerate().skip(2) {
        assert_eq!(a["map"], answers[i % 2]["map"], "request {i}");
    }
    let again = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&req)
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(again["feature_cache"], "hit");
    assert_eq!(cache.feature_computations(), 2);
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}

/// `inference_precision` (`HEATCORR_INFERENCE_PRECISION`) sets the precision of every model's
/// network: the response says which ran, and the bf16 map is the f32 one (the shipped card's, by the
/// uncached path) at nearly every vertex.
#[test]
fn the_server_sets_the_inference_precision() {
    let models = crate::common::shipped_models();
    let data = temp_dir("precision-data");
    let srv = default_model_server(&data, &models, |s| {
        s.inference_precision = Some(heatcorr::fmnet::host_net::Precision::Bf16);
    });
    let c = client();
    let (ma, mb, _) = upload_lumpy_and_bent(&c, &srv);
    let r = ok_json(
        c.post(srv.url("/v1/correspondences"))
            .json(&json!({"source": ma, "target": mb, "refine": "none"}))
            .send()
            .unwrap(),
        200,
        "Correspondence",
    );
    assert_eq!(r["precision"], "bf16");
    let shape = |id: &str| stored(&data, &format!("shapes/{id}.shape"));
    let f32_map = engine::correspond(
        &models.join("default"),
        &shape(&ma),
        &shape(&mb),
        &engine::MatchOptions {
            refine: "none".into(),
            reverse: false,
            fmap_orientation: None,
            partial_source: None,
            cancel: Default::default(),
        },
    )
    .unwrap();
    assert_eq!(f32_map.precision, "f32");
    let map = r["map"].as_array().unwrap();
    assert_eq!(map.len(), f32_map.map.len());
    let same = map
        .iter()
        .zip(&f32_map.map)
        .filter(|(x, y)| x.as_u64() == Some(**y as u64))
        .count();
    eprintln!(
        "bf16 and f32 maps agree at {same} of {} vertices",
        map.len()
    );
    assert!(same * 100 >= 95 * map.len(), "{same} of {}", map.len());
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}

// ---- content negotiation of a map: JSON, .npy, 406 ----

/// The map of a `.npy` answer (read by the crate's own reader: dtype, shape and length checked).
fn npy_map(r: Response) -> Vec<u32> {
    assert_eq!(r.status(), 200, "{}", r.url());
    assert_eq!(r.headers()["content-type"], "application/x-npy");
    let (shape, map) = heatcorr::npy::read_npy_u32(&r.bytes().unwrap()).expect("a uint32 .npy");
    assert_eq!(shape, vec![map.len()]);
    map
}

/// A default-model server with two ready meshes and one synchronous correspondence between them,
/// for the content negotiation of the map.
struct Negotiation {
    srv: TestServer,
    _data: TempDir,
    c: Client,
    req: Value,
    record: Value,
    map: Vec<u32>,
    n_vertices: usize,
}

impl Negotiation {
    fn start() -> Negotiation {
        let models = crate::common::shipped_models();
        let data = temp_dir("negotiate-data");
        let srv = default_model_server(&data, &models, |s| s.sync_budget_vertices = 2000);
        let c = client();
        let a = lumpy(3);
        let b = heatcorr::mesh::generate::bend(&a, -0.8);
        let (ma, mb) = (
            upload_ready(&c, &srv, off_text(&a)),
            upload_ready(&c, &srv, off_text(&b)),
        );
        let req = json!({"source": ma, "target": mb, "refine": "none"});
        let mut n = Negotiation {
            srv,
            _data: data,
            c,
            req,
            record: Value::Null,
            map: vec![],
            n_vertices: a.positions.len(),
        };
        let r = n.post(None, "", &n.req);
        assert!(r.headers()["vary"]
            .to_str()
            .unwrap()
            .to_ascii_lowercase()
            .contains("accept"));
        n.record = ok_json(r, 200, "Correspondence");
        n.map = map_of(&n.record);
        assert_eq!(n.map.len(), n.n_vertices);
        n
    }

    /// `POST /v1/correspondences{query}` with `body` and an Accept header, if any.
    fn post(&self, accept: Option<&str>, query: &str, body: &Value) -> Response {
        let mut r = self
            .c
            .post(self.srv.url(&format!("/v1/correspondences{query}")))
            .json(body);
        if let Some(a) = accept {
            r = r.header("accept", a);
        }
        r.send().unwrap()
    }

    /// `GET` the first correspondence (`{query}` appended) with an Accept header, if any.
    fn get(&self, accept: Option<&str>, query: &str) -> Response {
        let id = self.record["id"].as_str().unwrap();
        let mut r = self
            .c
            .get(self.srv.url(&format!("/v1/correspondences/{id}{query}")));
        if let Some(a) = accept {
            r = r.header("accept", a);
        }
        r.send().unwrap()
    }
}

/// `POST /v1/correspondences` answers JSON for no preference and wildcards, `.npy` where it weighs
/// more, 406 where neither; a format in the body or the query wins, and the two must agree.
#[test]
fn posted_correspondences_negotiate_json_npy_and_406() {
    let n = Negotiation::start();
    let (req, map) = (n.req.clone(), n.map.clone());
    let post = |accept: Option<&str>, query: &str, body: &Value| n.post(accept, query, body);
    // POST: JSON for no preference and wildcards, .npy where it weighs more, 406 where neither
    for accept in [
        "*/*",
        "application/*",
        "application/json",
        "text/html, */*;q=0.1",
    ] {
        let v = ok_json(post(Some(accept), "", &req), 200, "Correspondence");
        assert_eq!(map_of(&v), map, "{accept}");
    }
    for accept in [
        "application/x-npy",
        "application/json;q=0.5, application/x-npy",
        "application/json;q=0, */*",
    ] {
        assert_eq!(npy_map(post(Some(accept), "", &req)), map, "{accept}");
    }
    assert_eq!(npy_map(post(None, "?format=npy", &req)), map);
    let mut with_format = req.clone();
    with_format["format"] = json!("npy");
    assert_eq!(
        npy_map(post(Some("application/json"), "", &with_format)),
        map
    );
    for accept in [
        "text/html",
        "application/json;q=0, application/x-npy;q=0",
        "image/*",
    ] {
        let p = problem(post(Some(accept), "", &req), 406);
        assert_eq!(p["type"], "urn:heatcorr:problem:not-acceptable", "{accept}");
        assert_eq!(
            p["acceptable"],
            json!(["application/json", "application/x-npy"])
        );
    }
    problem(post(None, "?format=csv", &req), 422);
    // the body's format and the query's disagree
    problem(post(None, "?format=json", &with_format), 422);
    n.srv.stop();
}

/// `GET /v1/correspondences/{id}` makes the same choices as the POST, an explicit format winning
/// over Accept.
#[test]
fn a_stored_correspondence_negotiates_json_npy_and_406() {
    let n = Negotiation::start();
    let (c, srv) = (&n.c, &n.srv);
    let (record, map) = (n.record.clone(), n.map.clone());
    let get = |accept: Option<&str>, query: &str| n.get(accept, query);
    // GET by id: the same choices
    for accept in [None, Some("*/*"), Some("application/*;q=0.8")] {
        let v = ok_json(get(accept, ""), 200, "Correspondence");
        assert_eq!(v["map"], record["map"], "{accept:?}");
    }
    assert_eq!(npy_map(get(Some("application/x-npy"), "")), map);
    assert_eq!(
        npy_map(get(
            Some("application/json;q=0.1, application/x-npy;q=0.9"),
            ""
        )),
        map
    );
    assert_eq!(npy_map(get(None, "?format=npy")), map);
    // an explicit format wins over Accept
    assert_eq!(npy_map(get(Some("text/html"), "?format=npy")), map);
    let v = ok_json(
        get(Some("application/x-npy"), "?format=json"),
        200,
        "Correspondence",
    );
    assert_eq!(v["map"], record["map"]);
    let r = get(Some("text/html"), "");
    assert!(r.headers()["vary"].to_str().unwrap().contains("accept"));
    let p = problem(r, 406);
    assert!(p["detail"].as_str().unwrap().contains("text/html"), "{p}");
    problem(get(None, "?format=xml"), 422);
    let r = c
        .get(srv.url("/v1/correspondences/0123456789abcdef"))
        .header("accept", "application/x-npy")
        .send()
        .unwrap();
    problem(r, 404);
    n.srv.stop();
}

/// Over the synchronous budget: a job; while it has no map, `.npy` alone is a 409 with Retry-After,
/// a request that also takes JSON gets the job's status; then the map in either form.
#[test]
fn an_asynchronous_correspondence_negotiates_while_it_runs_and_after() {
    let n = Negotiation::start();
    let (c, srv) = (&n.c, &n.srv);
    let ma = n.req["source"].clone();
    let post = |accept: Option<&str>, query: &str, body: &Value| n.post(accept, query, body);
    // over the synchronous budget: a job; while it has no map, .npy alone is a 409 with Retry-After,
    // a request that also takes JSON gets the job's status; then the map in either form
    let big = upload_ready(c, srv, off_text(&lumpy(4)));
    let r = post(
        Some("application/x-npy"),
        "",
        &json!({"source": ma, "target": big, "refine": "none"}),
    );
    assert_eq!(r.status(), 202);
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let job = ok_json(r, 202, "CorrespondenceJob");
    let r = c
        .get(srv.url(&loc))
        .header("accept", "application/x-npy")
        .send()
        .unwrap();
    if r.status() == 409 {
        eprintln!("the job had no map yet: 409");
        assert!(r.headers().contains_key("retry-after"));
        let p = problem(r, 409);
        assert!(
            matches!(p["job_status"].as_str(), Some("queued" | "running")),
            "{p}"
        );
    } else {
        eprintln!("the job had already ended");
        assert_eq!(npy_map(r).len(), n.n_vertices);
    }
    let start = Instant::now();
    let map_async = loop {
        let r = c
            .get(srv.url(&loc))
            .header("accept", "application/x-npy, application/json;q=0.5")
            .send()
            .unwrap();
        assert_eq!(r.status(), 200);
        if r.headers()["content-type"] == "application/x-npy" {
            break npy_map(r);
        }
        let v = ok_json(r, 200, "CorrespondenceJob");
        assert!(
            matches!(v["status"].as_str(), Some("queued" | "running")),
            "{v}"
        );
        assert!(start.elapsed() < Duration::from_secs(120), "{v}");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(map_async.len(), n.n_vertices);
    let done = ok_json(c.get(srv.url(&loc)).send().unwrap(), 200, "Correspondence");
    assert_eq!(done["id"], job["id"]);
    assert_eq!(map_of(&done), map_async);
    n.srv.stop();
}

/// A pair's functional map is solved once per model and direction: asked for again, with another
/// refinement too, it comes from the cache and the map is the one the first request gave; the
/// opposite direction is its own solve; deleting a mesh forgets the solves it is in.
#[test]
fn a_pairs_functional_map_is_solved_once() {
    let models = crate::common::shipped_models();
    let data = temp_dir("solve-cache-data");
    let srv = default_model_server(&data, &models, |_| {});
    let c = client();
    let (ma, mb, b) = upload_lumpy_and_bent(&c, &srv);
    let cache = srv.server.as_ref().unwrap().app().match_cache.clone();
    let post = |req: Value| {
        ok_json(
            c.post(srv.url("/v1/correspondences"))
                .json(&req)
                .send()
                .unwrap(),
            200,
            "Correspondence",
        )
    };
    let first = post(json!({"source": ma, "target": mb, "refine": "none"}));
    assert_eq!(cache.solve_computations(), 1);
    let refined = post(json!({"source": ma, "target": mb, "refine": "zoomout"}));
    assert_eq!(
        cache.solve_computations(),
        1,
        "the second refinement solved again"
    );
    assert_eq!(refined["fmap_orientation"], first["fmap_orientation"]);
    let again = post(json!({"source": ma, "target": mb, "refine": "none"}));
    assert_eq!(again["map"], first["map"]);
    assert_eq!(cache.solve_computations(), 1);
    post(json!({"source": mb, "target": ma, "refine": "none"}));
    assert_eq!(
        cache.solve_computations(),
        2,
        "the opposite direction is its own solve"
    );
    // a deleted mesh takes its solves with it
    let deleted = c
        .delete(srv.url(&format!("/v1/meshes/{mb}")))
        .send()
        .unwrap();
    assert!(deleted.status().is_success(), "{}", deleted.status());
    let mb2 = upload_ready(&c, &srv, off_text(&b));
    let anew = post(json!({"source": ma, "target": mb2, "refine": "none"}));
    assert_eq!(cache.solve_computations(), 3);
    assert_eq!(
        anew["map"], first["map"],
        "the same meshes give the same map"
    );
    srv.stop();
    std::fs::remove_dir_all(data).ok();
}
