openapi: 3.1.0
info:
  title: heatcorr
  version: 0.1.0
  description: |
    Dense vertex-to-vertex correspondences between triangle meshes with FM-Net trained by heat kernels
    (Aygün, Lähner, Cremers, 3DV 2020). Every error is `application/problem+json` (RFC 9457).
    When API tokens are configured, every route but `/healthz` and `/readyz` needs
    `Authorization: Bearer <token>` (401 without one). A token carries a tenant and a scope: `read`
    (every GET), `write` (uploads, correspondences, training jobs, deleting the tenant's own resources),
    `admin` (everything, every tenant, the default switch, shipped models); too small a scope is 403.
    A mesh, correspondence, training job or trained model belongs to the tenant that made it: another
    tenant gets 404 for it, and lists show only the caller's own (shipped models are everyone's).
    `/metrics` takes the metrics token or an admin token.
    Every response carries `x-request-id` (the request's own, or a generated one).
servers:
  - url: http://127.0.0.1:8080
components:
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
  parameters:
    Id:
      name: id
      in: path
      required: true
      schema: {type: string, pattern: "^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,127}$"}
    MapAccept:
      name: Accept
      in: header
      required: false
      description: >-
        how the map is answered: application/json (the whole record; the default, and the choice on a tie)
        or application/x-npy (the map alone, a 1-D uint32 .npy). Weights (q) and wildcards (*/*,
        application/*) count as in RFC 9110; the most specific range that names a type decides, so
        `application/json;q=0, */*` takes only .npy. 406 when neither is acceptable. An explicit format
        (the query's, or the request body's) wins over Accept
      schema: {type: string, example: "application/x-npy, application/json;q=0.5"}
    MapFormat:
      name: format
      in: query
      required: false
      description: "the map's form, instead of Accept: json or npy (for clients that cannot set headers)"
      schema: {type: string, enum: [json, npy]}
    Limit:
      name: limit
      in: query
      required: false
      description: "the page's size: 1 to 1000 (default 100); 422 outside it"
      schema: {type: integer, minimum: 1, maximum: 1000, default: 100}
    Cursor:
      name: cursor
      in: query
      required: false
      description: >-
        opaque: the `next_cursor` of the page before (none: the first page). Pages follow the list's
        stable order (creation order) over what the caller may see; 422 for a cursor this list did not make
      schema: {type: string}
    RequestId:
      name: x-request-id
      in: header
      required: false
      schema: {type: string, maxLength: 200}
  headers:
    Location:
      schema: {type: string}
    RetryAfter:
      description: Seconds to wait before retrying.
      schema: {type: integer}
  schemas:
    Problem:
      type: object
      required: [type, title, status, detail]
      properties:
        type: {type: string, description: "urn:heatcorr:problem:<kind>"}
        title: {type: string}
        status: {type: integer}
        detail: {type: string}
        instance: {type: string}
        request_id: {type: string}
    Health:
      type: object
      required: [status]
      properties:
        status: {type: string, enum: [ok]}
    Ready:
      type: object
      required: [status, database, default_model]
      properties:
        status: {type: string, enum: [ready]}
        database: {type: string}
        default_model: {type: string}
    Warning:
      type: object
      required: [kind]
      properties:
        kind:
          type: string
          enum: [boundary-edges, boundary-loops, genus, non-manifold-edges, non-manifold-vertices, connected-components, inconsistent-orientation]
          description: >-
            boundary-loops: closed chains of boundary edges, each a hole (or a scan's open border); genus: the
            handles of a connected, edge-manifold surface (a body is 0; surfaces glued where they touched add one
            each)
        count: {type: integer}
        genus: {type: integer}
    Mesh:
      type: object
      required: [id, status, vertices, faces, warnings]
      properties:
        id: {type: string}
        status: {type: string, enum: [preprocessing, ready, failed]}
        vertices: {type: integer, description: vertices of the file as uploaded}
        faces: {type: integer}
        warnings: {type: array, items: {$ref: "#/components/schemas/Warning"}}
        format: {type: [string, "null"], enum: ["obj", "gltf", "glb", "ply", "off", null]}
        bytes: {type: integer}
        content_hash: {type: string, description: hex SHA-256 of the uploaded bytes}
        error: {type: [string, "null"], description: why preprocessing failed}
        report: {type: [object, "null"], description: "preprocessing report (residuals, timings)"}
        created_at: {type: string}
        updated_at: {type: string}
    MeshList:
      type: object
      required: [meshes, next_cursor]
      properties:
        meshes: {type: array, items: {$ref: "#/components/schemas/Mesh"}}
        next_cursor: {type: [string, "null"], description: "the cursor of the next page; null on the last page"}
    CorrespondenceRequest:
      type: object
      required: [source, target]
      properties:
        source: {type: string, description: mesh id}
        target: {type: string, description: mesh id}
        model: {type: string, description: model id (default model when absent)}
        refine: {type: string, enum: [none, zoomout, zoomout-select], default: zoomout-select, description: "the default is the one `heatcorr match --refine` has (correspond::DEFAULT_REFINE; docs/RESULTS.md 'One refinement default'). none: the network's map; zoomout: ZoomOut from it; zoomout-select: ZoomOut from the network's map, from the SHOT nearest-neighbour map and from the nearest-neighbour map in the network's learned features, keeping the one with the highest orientation score (fewer left/right swaps; about four times zoomout's refinement time)"}
        direction: {type: string, enum: [source-to-target, target-to-source], default: source-to-target}
        format: {type: string, enum: [json, npy], description: "npy: the map as a .npy file (like Accept: application/x-npy)"}
        fmap_orientation: {type: number, minimum: 0, maximum: 10000, description: "weight of the orientation-aware term (Ren et al. 2018) in the functional-map solve; 0: the network's plain least squares; absent: the solve the model was trained with (train --fmap-orientation; the response says which weight was used). On FAUST test pairs 100 halved the network-alone error (refine none) and roughly doubled the matching time (docs/RESULTS.md 'Orientation in the solve'); 422 outside 0..10000"}
        partial_source: {type: boolean, default: false, description: "the source is a part of the target (a scan with holes or a cut region): the source's upload is preprocessed again at the target's area (so SHOT's support is the whole's; cached per pair) and the functional map is solved as the pullback from the whole to the part; the maps are slanted (the part's basis in proportion to its share of the whole's area). On FAUST test pairs with 20 % of each source's area cut this lowered the mean error x100 of the network alone from 13.56 to 7.70 and of zoomout-select from 5.88 to 2.46 with the default model of that day (docs/RESULTS.md 'Partial sources at the whole's scale, solved as the pullback', 'Slanted ZoomOut for partial sources'; with the default since, 4.50 and 2.66, 'A fourth stage'). The first request for a pair pays the part's preprocessing (timings_ms.preprocess_partial). 422 with direction target-to-source"}
    OrientationScore:
      type: object
      properties:
        score: {type: number, description: "(preserving - reversing) / (preserving + reversing)"}
        preserving: {type: integer, description: source vertices whose local map keeps orientation}
        reversing: {type: integer, description: source vertices whose local map mirrors}
    CorrespondenceUpload:
      type: object
      required: [source, target]
      properties:
        source: {type: string, format: binary}
        target: {type: string, format: binary}
        model: {type: string}
        refine: {type: string, enum: [none, zoomout, zoomout-select]}
        direction: {type: string, enum: [source-to-target, target-to-source]}
        format: {type: string, enum: [json, npy]}
        fmap_orientation: {type: string, description: "a number from 0 to 10000 (see CorrespondenceRequest)"}
        partial_source: {type: string, enum: ["true", "false"], description: "see CorrespondenceRequest"}
    Correspondence:
      type: object
      required: [id, map, confidence, source_vertices, target_vertices, model, timings_ms]
      properties:
        id: {type: string}
        status: {type: string, enum: [succeeded]}
        map: {type: array, items: {type: integer}, description: "map[i] is the target vertex matched to source vertex i (upload order)"}
        confidence: {type: array, items: {type: number}}
        source: {type: string}
        target: {type: string}
        source_vertices: {type: integer}
        target_vertices: {type: integer}
        direction: {type: string, enum: [source-to-target, target-to-source]}
        refine: {type: string, enum: [none, zoomout, zoomout-select]}
        fmap_orientation: {type: number, description: the weight of the orientation-aware solve used (0 when off)}
        partial_source: {type: boolean, description: "whether the source was matched as a part of the target (see CorrespondenceRequest)"}
        precision: {type: string, enum: [f32, bf16], description: "the precision of the network's products: the model card's inference_precision unless the server sets inference_precision (HEATCORR_INFERENCE_PRECISION); bf16 rounds their inputs (AMX tiles where the CPU has them), docs/RESULTS.md 'Inference in bf16'"}
        selection:
          type: object
          description: |
            Only with refine zoomout-select: the orientation score of the ZoomOut answer
            from each start, in [-1, 1] (+1: the map keeps orientation everywhere, -1: mirrors
            everywhere; a map with a part swapped left for right scores lower), and the start kept:
            the better of the descriptors' and features' answers if it scores higher than the
            network's by more than margin, else the network's.
          properties:
            network: {$ref: "#/components/schemas/OrientationScore"}
            descriptors: {$ref: "#/components/schemas/OrientationScore"}
            features: {$ref: "#/components/schemas/OrientationScore"}
            chosen: {type: string, enum: [network, descriptors, features]}
            margin: {type: number, description: "how much higher another start's score had to be than the network's to replace it"}
        model: {type: string}
        timings_ms:
          type: object
          description: |
            Wall-clock milliseconds per phase on the server: load_model and load_shapes (~0 when
            cached in memory), network (~0 on a feature-cache hit), fmap (the least-squares C),
            point_map (spectral nearest neighbour), refine (ZoomOut), lift (to the uploaded
            vertices), total.
          properties:
            load_model: {type: number}
            load_shapes: {type: number}
            network: {type: number}
            fmap: {type: number}
            point_map: {type: number}
            refine: {type: number}
            lift: {type: number}
            total: {type: number}
        feature_cache:
          type: string
          enum: [hit, miss, shared]
          description: |
            hit: the learned network features of both shapes under this model came from the server's
            in-memory cache (FM-Net is Siamese: a shape's features do not depend on the pair), so no
            network ran; miss: at least one was computed by this request (and is cached now); shared:
            none was computed by this request, but at least one was being computed by a concurrent
            request, which this one waited for (concurrent misses of the same shape and model run the
            network once).
    CorrespondenceJob:
      type: object
      required: [id, status]
      properties:
        id: {type: string}
        status: {type: string, enum: [queued, running, succeeded, failed, cancelled]}
        error: {type: [string, "null"]}
    ScheduleStep:
      type: object
      required: [from_iteration, t]
      properties:
        from_iteration: {type: integer, minimum: 0}
        t: {type: number, exclusiveMinimum: 0}
    TrainingRequest:
      type: object
      required: [meshes, iterations]
      properties:
        meshes: {type: array, items: {type: string}, minItems: 2}
        loss:
          type: string
          enum: [heat, geodesic, supervised]
          default: heat
          description: >-
            heat: the heat-kernel loss at the schedule's t; geodesic: the geodesic-matrix loss on a pool of
            max(2000, vertices_per_step) vertices per mesh whose geodesics are computed at job start;
            supervised: Litany et al.'s soft-error loss against the ground truth named by ground_truth
            (required with it), on pools of max(2000, vertices_per_step) vertex indices (at most the vertex
            count) drawn once from the seed and the same on every mesh
        iterations: {type: integer, minimum: 1}
        schedule:
          type: array
          items: {$ref: "#/components/schemas/ScheduleStep"}
          description: heat-decay schedule; first step at from_iteration 0, strictly increasing
        vertices_per_step: {type: integer, minimum: 3, default: 1500}
        learning_rate: {type: number, default: 0.001}
        seed: {type: integer, default: 0}
        base_model:
          type: [string, "null"]
          description: >-
            a registered model id to fine-tune from: the job starts from its weights and keeps its network
            configuration and k (a job resumed after a restart continues from its checkpoint instead).
            422 when the model is unknown or cannot be loaded, when the meshes were preprocessed with other
            parameters than the model's, have fewer than its k eigenpairs, or vertices_per_step is below k
        name: {type: [string, "null"]}
        ground_truth:
          type: string
          enum: [identity]
          description: >-
            the ground truth of loss supervised (required there; 422 with the other losses). identity:
            vertex i is the same body point on every listed mesh (meshes in vertex-to-vertex correspondence
            by index, like registrations of one template, e.g. FAUST). 422 unless every mesh has the same
            number of uploaded vertices and its preprocessing kept them in their order (no vertex welded,
            removed or simplified away: the processing mesh's vertices are exactly the uploaded ones); the
            detail names the mesh that breaks it
        orientation_weight:
          type: number
          minimum: 0
          default: 0
          description: >-
            weight of the orientation-aware term added to the loss (Ren et al. 2018 operators of 8 wave
            kernel signatures; a left/right swap anticommutes with them). 0 is the paper's objective; the
            shipped model used 1000. 422 when negative or not finite
        fmap_orientation_weight:
          type: number
          minimum: 0
          maximum: 10000
          description: >-
            weight of the orientation-aware term inside the functional-map solve during training
            (heatcorr train --fmap-orientation; the shipped default model used 100). The model records it
            and correspondences use the same solve. Absent: the base model's when fine-tuning, else 0
            (plain least squares). 422 outside 0..10000
    TrainingJob:
      type: object
      required: [id, status, iteration, iterations, t, loss_summary, iterations_per_second, eta_seconds, model, error]
      properties:
        id: {type: string}
        status: {type: string, enum: [queued, running, succeeded, failed, cancelled]}
        iteration: {type: integer}
        iterations: {type: integer}
        t: {type: [number, "null"]}
        loss_history:
          type: array
          items: {type: array, items: {type: number}}
          description: >-
            the whole history, [[iteration, loss], ...]: in one job's GET, the answer to a submission or
            a cancel, and events asked for with `?history=full`; lists and progress events carry
            `loss_summary` only (the history grows with the run: 250 kB at 10k iterations)
        loss_summary: {$ref: "#/components/schemas/LossSummary"}
        iterations_per_second: {type: [number, "null"]}
        eta_seconds: {type: [number, "null"]}
        model: {type: [string, "null"]}
        base_model: {type: [string, "null"], description: the model this job fine-tunes from (null from scratch)}
        error: {type: [string, "null"]}
        cancel_requested: {type: boolean}
        attempts: {type: integer, description: "how many times a server started it (more than 1: resumed from its checkpoint after a restart, or by another server after its own died)"}
        created_at: {type: string}
        started_at: {type: [string, "null"]}
        finished_at: {type: [string, "null"]}
        spec: {$ref: "#/components/schemas/TrainingRequest"}
    LossSummary:
      type: object
      description: a bounded summary of the loss history, its size independent of the run's length
      required: [points, recent, downsampled]
      properties:
        points: {type: integer, description: how many entries the whole history has}
        recent: {type: array, items: {type: array, items: {type: number}}, description: "the last 100 [iteration, loss] entries"}
        downsampled: {type: array, items: {type: array, items: {type: number}}, description: "at most 200 entries evenly spaced over the whole history, its first and last included"}
    TrainingJobList:
      type: object
      required: [jobs, next_cursor]
      properties:
        jobs: {type: array, items: {$ref: "#/components/schemas/TrainingJob"}}
        next_cursor: {type: [string, "null"], description: "the cursor of the next page; null on the last page"}
    Model:
      type: object
      required: [id, default, source, card]
      properties:
        id: {type: string}
        default: {type: boolean}
        source: {type: string, enum: [shipped, trained]}
        job: {type: [string, "null"]}
        created_at: {type: string}
        base_model:
          type: [string, "null"]
          description: the model it was fine-tuned from (also card.base_model); null when trained from scratch or shipped
        card: {type: object, description: "the model card (card.json): architecture, k, preprocessing, the training run (train; train.init, when present, is the model the run started from: its weights' SHA-256 and its own run), the weights' digests"}
    ModelList:
      type: object
      required: [models, default, next_cursor]
      properties:
        models: {type: array, items: {$ref: "#/components/schemas/Model"}}
        default: {type: [string, "null"]}
        next_cursor: {type: [string, "null"], description: "the cursor of the next page; null on the last page"}
  responses:
    BadRequest:
      description: malformed request (unreadable JSON or multipart)
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    Unauthorized:
      description: no valid bearer token (when tokens are configured)
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    Forbidden:
      description: the token's scope is too small for this request
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    NotAcceptable:
      description: the Accept header allows neither application/json nor application/x-npy; `acceptable` lists them
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    NotFound:
      description: unknown route or id
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    MethodNotAllowed:
      description: the route exists, the method does not
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    Conflict:
      description: the resource is in a state that does not allow this
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    PayloadTooLarge:
      description: the body exceeds the configured limit
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    UnsupportedMediaType:
      description: the body's content type is not accepted here
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    Unprocessable:
      description: validation failed (invalid mesh, too many vertices, bad field); detail says why
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    TooManyRequests:
      description: too many queued jobs
      headers: {Retry-After: {$ref: "#/components/headers/RetryAfter"}}
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    Internal:
      description: unexpected server error
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    NotImplemented:
      description: the module behind this route is not available in this build
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
    Unavailable:
      description: busy (retry after), not ready, or the request timed out
      headers: {Retry-After: {$ref: "#/components/headers/RetryAfter"}}
      content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
paths:
  /healthz:
    get:
      operationId: healthz
      summary: liveness
      responses:
        "200": {description: alive, content: {application/json: {schema: {$ref: "#/components/schemas/Health"}}}}
        "405": {$ref: "#/components/responses/MethodNotAllowed"}
  /readyz:
    get:
      operationId: readyz
      summary: readiness (the database and the file store answer, the default model is loaded)
      responses:
        "200": {description: ready, content: {application/json: {schema: {$ref: "#/components/schemas/Ready"}}}}
        "503": {$ref: "#/components/responses/Unavailable"}
  /metrics:
    get:
      operationId: metrics
      summary: Prometheus metrics
      responses:
        "200": {description: text exposition format, content: {text/plain: {schema: {type: string}}}}
  /openapi.yaml:
    get:
      operationId: openapi
      summary: this document
      responses:
        "200": {description: OpenAPI 3.1, content: {application/yaml: {schema: {type: string}}}}
  /v1/meshes:
    post:
      operationId: uploadMesh
      summary: upload a mesh (OBJ, glTF/GLB, PLY, OFF; format detected from content)
      security: [{bearer: []}, {}]
      parameters: [{$ref: "#/components/parameters/RequestId"}]
      requestBody:
        required: true
        content:
          application/octet-stream: {schema: {type: string, format: binary}}
          model/obj: {schema: {type: string}}
          model/gltf-binary: {schema: {type: string, format: binary}}
          model/gltf+json: {schema: {type: string}}
          multipart/form-data:
            schema:
              type: object
              required: [file]
              properties: {file: {type: string, format: binary}}
      responses:
        "201":
          description: new mesh; preprocessing scheduled
          headers: {Location: {$ref: "#/components/headers/Location"}}
          content: {application/json: {schema: {$ref: "#/components/schemas/Mesh"}}}
        "200":
          description: the same file with the same preprocessing parameters was uploaded before (by this tenant), and is preprocessing or ready
          headers: {Location: {$ref: "#/components/headers/Location"}}
          content: {application/json: {schema: {$ref: "#/components/schemas/Mesh"}}}
        "202":
          description: the same file had failed preprocessing; it is stored and preprocessed again (a failure such as a full disk is not permanent)
          headers: {Location: {$ref: "#/components/headers/Location"}}
          content: {application/json: {schema: {$ref: "#/components/schemas/Mesh"}}}
        "400": {$ref: "#/components/responses/BadRequest"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "413": {$ref: "#/components/responses/PayloadTooLarge"}
        "422": {$ref: "#/components/responses/Unprocessable"}
        "500": {$ref: "#/components/responses/Internal"}
        "501": {$ref: "#/components/responses/NotImplemented"}
    get:
      operationId: listMeshes
      parameters: [{$ref: "#/components/parameters/Limit"}, {$ref: "#/components/parameters/Cursor"}]
      responses:
        "200": {description: a page of the meshes, content: {application/json: {schema: {$ref: "#/components/schemas/MeshList"}}}}
        "422": {$ref: "#/components/responses/Unprocessable"}
  /v1/meshes/{id}:
    parameters: [{$ref: "#/components/parameters/Id"}]
    get:
      operationId: getMesh
      responses:
        "200": {description: the mesh, content: {application/json: {schema: {$ref: "#/components/schemas/Mesh"}}}}
        "404": {$ref: "#/components/responses/NotFound"}
    delete:
      operationId: deleteMesh
      security: [{bearer: []}, {}]
      responses:
        "204": {description: deleted}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "404": {$ref: "#/components/responses/NotFound"}
  /v1/correspondences:
    post:
      operationId: createCorrespondence
      summary: dense map from source to target (JSON naming meshes, or multipart one-shot)
      security: [{bearer: []}, {}]
      parameters:
        - {$ref: "#/components/parameters/MapAccept"}
        - {$ref: "#/components/parameters/MapFormat"}
      requestBody:
        required: true
        content:
          application/json: {schema: {$ref: "#/components/schemas/CorrespondenceRequest"}}
          multipart/form-data: {schema: {$ref: "#/components/schemas/CorrespondenceUpload"}}
      responses:
        "200":
          description: the map, in the vertex order of the files as uploaded
          headers: {Location: {$ref: "#/components/headers/Location"}}
          content:
            application/json: {schema: {$ref: "#/components/schemas/Correspondence"}}
            application/x-npy: {schema: {type: string, format: binary, description: 1-D uint32 array}}
        "202":
          description: >-
            over the synchronous budget: the job's status, always JSON; poll it at Location (Accept
            `application/x-npy, application/json;q=0.5` there gives the status while the job runs, then the map as .npy)
          headers: {Location: {$ref: "#/components/headers/Location"}}
          content: {application/json: {schema: {$ref: "#/components/schemas/CorrespondenceJob"}}}
        "400": {$ref: "#/components/responses/BadRequest"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "406": {$ref: "#/components/responses/NotAcceptable"}
        "409": {$ref: "#/components/responses/Conflict"}
        "413": {$ref: "#/components/responses/PayloadTooLarge"}
        "415": {$ref: "#/components/responses/UnsupportedMediaType"}
        "422": {$ref: "#/components/responses/Unprocessable"}
        "429": {$ref: "#/components/responses/TooManyRequests"}
        "501": {$ref: "#/components/responses/NotImplemented"}
        "503": {$ref: "#/components/responses/Unavailable"}
  /v1/correspondences/{id}:
    parameters: [{$ref: "#/components/parameters/Id"}]
    get:
      operationId: getCorrespondence
      parameters:
        - {$ref: "#/components/parameters/MapAccept"}
        - {$ref: "#/components/parameters/MapFormat"}
      responses:
        "200":
          description: the result (JSON or .npy, see Accept and format), or the job's JSON status while it has no map
          headers: {Vary: {schema: {type: string, enum: ["accept"]}}}
          content:
            application/json:
              schema:
                oneOf:
                  - {$ref: "#/components/schemas/Correspondence"}
                  - {$ref: "#/components/schemas/CorrespondenceJob"}
            application/x-npy: {schema: {type: string, format: binary, description: 1-D uint32 array}}
        "404": {$ref: "#/components/responses/NotFound"}
        "406": {$ref: "#/components/responses/NotAcceptable"}
        "409":
          description: >-
            only .npy is acceptable (format=npy, or an Accept without JSON) but the job has no map: queued or
            running (with Retry-After), failed or cancelled; `job_status` is the job's status
          headers: {Retry-After: {$ref: "#/components/headers/RetryAfter"}}
          content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
        "422": {$ref: "#/components/responses/Unprocessable"}
    delete:
      operationId: deleteCorrespondence
      summary: delete the result (its file and record; a queued job is cancelled)
      security: [{bearer: []}, {}]
      responses:
        "204": {description: deleted}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "403": {$ref: "#/components/responses/Forbidden"}
        "404": {$ref: "#/components/responses/NotFound"}
        "409": {$ref: "#/components/responses/Conflict"}
  /v1/correspondences/{id}/visualization.glb:
    parameters: [{$ref: "#/components/parameters/Id"}]
    get:
      operationId: getCorrespondenceVisualization
      summary: source and target in one GLB with matching vertex colours
      responses:
        "200": {description: GLB, content: {model/gltf-binary: {schema: {type: string, format: binary}}}}
        "404": {$ref: "#/components/responses/NotFound"}
        "409": {$ref: "#/components/responses/Conflict"}
        "501": {$ref: "#/components/responses/NotImplemented"}
  /v1/correspondences/{id}/view:
    parameters: [{$ref: "#/components/parameters/Id"}]
    get:
      operationId: getCorrespondenceView
      summary: "an HTML viewer: source and target side by side, coloured by the map, with orbit controls"
      description: "One self-contained page (three.js, the geometry and the script inlined; it fetches nothing, so it works offline and where bearer tokens are required). Each target vertex is coloured by its position in the target's bounding box; each source vertex takes the colour of the target vertex it is matched to."
      responses:
        "200": {description: the viewer page, content: {text/html: {schema: {type: string}}}}
        "404": {$ref: "#/components/responses/NotFound"}
        "409": {$ref: "#/components/responses/Conflict"}
        "501": {$ref: "#/components/responses/NotImplemented"}
  /v1/training-jobs:
    post:
      operationId: createTrainingJob
      security: [{bearer: []}, {}]
      requestBody:
        required: true
        content: {application/json: {schema: {$ref: "#/components/schemas/TrainingRequest"}}}
      responses:
        "202":
          description: queued
          headers: {Location: {$ref: "#/components/headers/Location"}}
          content: {application/json: {schema: {$ref: "#/components/schemas/TrainingJob"}}}
        "400": {$ref: "#/components/responses/BadRequest"}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "409":
          description: a mesh is not ready, or `name` is taken (a registered model, a shipped model's directory, the reserved name `default`, or the name a queued or running job will publish); refused before any work
          content: {application/problem+json: {schema: {$ref: "#/components/schemas/Problem"}}}
        "415": {$ref: "#/components/responses/UnsupportedMediaType"}
        "422": {$ref: "#/components/responses/Unprocessable"}
        "429": {$ref: "#/components/responses/TooManyRequests"}
        "501": {$ref: "#/components/responses/NotImplemented"}
    get:
      operationId: listTrainingJobs
      parameters: [{$ref: "#/components/parameters/Limit"}, {$ref: "#/components/parameters/Cursor"}]
      responses:
        "200": {description: a page of the training jobs, content: {application/json: {schema: {$ref: "#/components/schemas/TrainingJobList"}}}}
        "422": {$ref: "#/components/responses/Unprocessable"}
  /v1/training-jobs/{id}:
    parameters: [{$ref: "#/components/parameters/Id"}]
    get:
      operationId: getTrainingJob
      responses:
        "200": {description: the job, content: {application/json: {schema: {$ref: "#/components/schemas/TrainingJob"}}}}
        "404": {$ref: "#/components/responses/NotFound"}
  /v1/training-jobs/{id}/events:
    parameters:
      - {$ref: "#/components/parameters/Id"}
      - name: Last-Event-ID
        in: header
        required: false
        schema: {type: string}
      - name: history
        in: query
        required: false
        description: "summary (the default): events carry loss_summary only; full: also the whole loss_history"
        schema: {type: string, enum: [summary, full], default: summary}
    get:
      operationId: trainingJobEvents
      summary: a continuous stream of server-sent events (progress, end) carrying the TrainingJob view
      description: |
        One connection follows the job: first its current state (with `retry: 1000`), then a
        `progress` event whenever its iteration or status changes, a `: keep-alive` comment every 10 s
        while nothing changes, and finally one `end` event once the job is succeeded, failed or
        cancelled, after which the server closes the stream. Event ids are `<iteration>-<status>`: a
        client reconnecting with Last-Event-ID gets only newer states; one that already saw the
        terminal state gets 204 (EventSource then stops). The stream also ends when the server shuts
        down.
      responses:
        "200": {description: the event stream, content: {text/event-stream: {schema: {type: string}}}}
        "204": {description: the client has seen the terminal state}
        "404": {$ref: "#/components/responses/NotFound"}
        "422": {$ref: "#/components/responses/Unprocessable"}
  /v1/training-jobs/{id}/cancel:
    parameters: [{$ref: "#/components/parameters/Id"}]
    post:
      operationId: cancelTrainingJob
      security: [{bearer: []}, {}]
      responses:
        "200": {description: "cancelled (queued), or cancel requested (running)", content: {application/json: {schema: {$ref: "#/components/schemas/TrainingJob"}}}}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "404": {$ref: "#/components/responses/NotFound"}
        "409": {$ref: "#/components/responses/Conflict"}
  /v1/models:
    get:
      operationId: listModels
      parameters: [{$ref: "#/components/parameters/Limit"}, {$ref: "#/components/parameters/Cursor"}]
      responses:
        "200": {description: a page of the registry, content: {application/json: {schema: {$ref: "#/components/schemas/ModelList"}}}}
        "422": {$ref: "#/components/responses/Unprocessable"}
  /v1/models/{id}:
    parameters: [{$ref: "#/components/parameters/Id"}]
    get:
      operationId: getModel
      summary: the model card
      responses:
        "200": {description: the model, content: {application/json: {schema: {$ref: "#/components/schemas/Model"}}}}
        "404": {$ref: "#/components/responses/NotFound"}
    delete:
      operationId: deleteModel
      description: refused (409) for the default model and for the base model of a queued or running training job; shipped models need the admin scope (403)
      security: [{bearer: []}, {}]
      responses:
        "204": {description: deleted}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "403": {$ref: "#/components/responses/Forbidden"}
        "404": {$ref: "#/components/responses/NotFound"}
        "409": {$ref: "#/components/responses/Conflict"}
  /v1/models/{id}/default:
    parameters: [{$ref: "#/components/parameters/Id"}]
    post:
      operationId: setDefaultModel
      description: needs the admin scope when tokens are configured
      security: [{bearer: []}, {}]
      responses:
        "200": {description: now the default, content: {application/json: {schema: {$ref: "#/components/schemas/Model"}}}}
        "401": {$ref: "#/components/responses/Unauthorized"}
        "403": {$ref: "#/components/responses/Forbidden"}
        "404": {$ref: "#/components/responses/NotFound"}
