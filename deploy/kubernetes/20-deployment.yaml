# The heatcorr replicas. They share one PostgreSQL database (metadata, the job queue: a job is claimed
# by one replica) and one bucket (the bytes), so any replica answers any request.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: heatcorr
  namespace: heatcorr
  labels:
    app.kubernetes.io/name: heatcorr
    app.kubernetes.io/component: server
spec:
  # the HPA (50-hpa.yaml) takes over the count; 3 is its minimum
  replicas: 3
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: heatcorr
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # a new pod is ready before an old one goes, so a rollout never lowers the capacity
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: heatcorr
        app.kubernetes.io/component: server
    spec:
      # the service does not call the Kubernetes API
      automountServiceAccountToken: false
      # preStop pause (5 s) + HEATCORR_SHUTDOWN_GRACE_S (30 s) for requests in flight + 25 s for
      # running jobs to checkpoint back into the queue and preprocessing in progress to finish
      terminationGracePeriodSeconds: 60
      # for every container of the pod
      securityContext:
        # the image's user (Dockerfile: useradd --uid 10001)
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # spread the replicas over nodes, so that one node going down leaves the others serving
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: heatcorr
              app.kubernetes.io/component: server
      containers:
        - name: heatcorr
          # replace with the image built from the repository's Dockerfile, pushed to a registry the
          # cluster can pull from
          image: registry.example.com/heatcorr:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          envFrom:
            - configMapRef:
                name: heatcorr-config
            - secretRef:
                name: heatcorr-secrets
          env:
            # the image's defaults, stated here because the probes, the Service and the volumes rely on them
            - name: HEATCORR_ADDR
              value: "0.0.0.0:8080"
            - name: HEATCORR_DATA_DIR
              value: /var/lib/heatcorr
          resources:
            # The work is CPU-bound (eigen solves, the network, ZoomOut). A request of 1 CPU / 1Gi
            # covers a replica serving correspondences (well under 1 GiB); the HPA scales on CPU
            # against this request. Limits of 2 CPU / 3Gi leave room for bursts: preprocessing a
            # 50k-vertex mesh (~0.5 GB) or a training job (1-2 GB) beside the correspondences.
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 3Gi
          # the user and the seccomp profile are the pod's (above); these exist per container only
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            privileged: false
            capabilities:
              drop: ["ALL"]
          # Starting runs the migrations (once, under an advisory lock) and registers the shipped
          # models; up to 2 min before liveness applies.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # /healthz answers 200 while the process serves; it does not depend on the database, so a
          # database outage makes pods unready, not restarted
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            # generous: a replica busy on CPU-bound work may answer slowly
            timeoutSeconds: 5
            failureThreshold: 6
          # /readyz answers 503 while the database or the object store cannot be reached or no model
          # is loaded: the Service then sends no requests to the pod
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            # The server stops accepting at SIGTERM; this pause lets the endpoints controller and the
            # proxies drop the pod first, so no new request reaches a closing server.
            preStop:
              exec:
                command: ["sleep", "5"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/heatcorr
            - name: tmp
              mountPath: /tmp
      volumes:
        # With an object store the data directory holds only this replica's scratch files and caches
        # (the root filesystem is read-only); it is lost with the pod, which is fine.
        - name: data
          emptyDir:
            sizeLimit: 8Gi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
