# The apprentice server: one replica (SQLite has one writer) with a persistent volume.
#   kubectl apply -f deploy/kubernetes/
# For several replicas on one PostgreSQL, apply postgres/ (and workers.yaml) instead of this file.
apiVersion: v1
kind: ConfigMap
metadata:
  name: apprentice-config
data:
  apprentice.toml: |
    grpc_addr = "0.0.0.0:50051"
    http_addr = "0.0.0.0:8080"
    data_dir = "/var/lib/apprentice"
    durability = "normal"
    max_batch_steps = 4096
  track-dagger.json: |
    {"name": "track-dagger", "observation_dim": 10,
     "action_space": {"continuous": {"low": [-1.0, 0.0], "high": [1.0, 1.0]}},
     "algorithm": "dagger", "beta": {"kind": "first_then_zero"},
     "learner": {"kind": "ridge", "lambda": 0.01}, "quota": {"episodes": 3},
     "iterations": 10, "seed": 1, "environment": {"name": "track", "seed": 1},
     "evaluation_episodes": 5}
---
# Replace these before use: kubectl create secret generic apprentice-tokens --from-literal=...
apiVersion: v1
kind: Secret
metadata:
  name: apprentice-tokens
type: Opaque
stringData:
  tokens: "admin:replace-with-a-long-admin-token,worker:replace-with-a-long-worker-token"
  admin: replace-with-a-long-admin-token
  worker: replace-with-a-long-worker-token
---
apiVersion: v1
kind: Service
metadata:
  name: apprentice
  labels:
    app: apprentice-server
spec:
  selector:
    app: apprentice-server
  ports:
    - name: grpc
      port: 50051
      targetPort: 50051
      appProtocol: grpc
    - name: http
      port: 8080
      targetPort: 8080
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: apprentice-server
spec:
  serviceName: apprentice
  replicas: 1
  selector:
    matchLabels:
      app: apprentice-server
  template:
    metadata:
      labels:
        app: apprentice-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 60
      containers:
        - name: server
          image: apprentice:latest
          args: ["serve", "--config", "/etc/apprentice/apprentice.toml"]
          env:
            - name: APPRENTICE_LOG_FORMAT
              value: json
            - name: APPRENTICE_TOKENS
              valueFrom:
                secretKeyRef:
                  name: apprentice-tokens
                  key: tokens
          ports:
            - name: grpc
              containerPort: 50051
            - name: http
              containerPort: 8080
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: 8080
            periodSeconds: 10
            failureThreshold: 6
          volumeMounts:
            - name: data
              mountPath: /var/lib/apprentice
            - name: config
              mountPath: /etc/apprentice
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: apprentice-config
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
