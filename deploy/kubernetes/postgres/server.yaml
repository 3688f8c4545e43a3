# The apprentice server on PostgreSQL: two replicas that share one database.
#   kubectl apply -f deploy/kubernetes/postgres/ -f deploy/kubernetes/workers.yaml
# Apply this folder or ../server.yaml (one replica on SQLite, a persistent volume), not both:
# both define the ConfigMap, the Secret and the Service under the same names, so that
# ../workers.yaml works unchanged with either. `kubectl apply -f deploy/kubernetes/` does not
# descend into this folder.
#
# Every replica serves every run. One replica at a time trains each run; it holds a lease in
# the database and renews it, and another replica takes the run over within 15 s of its death.
# Labeling leases are handed out once across the replicas. The data folder holds nothing that
# matters, so it is an emptyDir. Each replica exports its own /metrics.
apiVersion: v1
kind: ConfigMap
metadata:
  name: apprentice-config
data:
  apprentice.toml: |
    grpc_addr = "0.0.0.0:50051"
    http_addr = "0.0.0.0:8080"
    data_dir = "/var/lib/apprentice"
    max_batch_steps = 4096
    shutdown_grace_seconds = 10
  track-dagger.json: |
    {"name": "track-dagger", "observation_dim": 10,
     "action_space": {"continuous": {"low": [-1.0, 0.0], "high": [1.0, 1.0]}},
     "algorithm": "dagger", "beta": {"kind": "first_then_zero"},
     "learner": {"kind": "ridge", "lambda": 0.01}, "quota": {"episodes": 3},
     "iterations": 10, "seed": 1, "environment": {"name": "track", "seed": 1},
     "evaluation_episodes": 5}
---
# Replace these before use: kubectl create secret generic apprentice-tokens --from-literal=...
# database-url: the password is the one in postgres.yaml's Secret (percent-encode any character
# other than letters, digits and - . _ ~). With a managed PostgreSQL, its URL, for example
# postgres://apprentice:PASSWORD@HOST:5432/apprentice?sslmode=require
apiVersion: v1
kind: Secret
metadata:
  name: apprentice-tokens
type: Opaque
stringData:
  tokens: "admin:replace-with-a-long-admin-token,worker:replace-with-a-long-worker-token"
  admin: replace-with-a-long-admin-token
  worker: replace-with-a-long-worker-token
  database-url: postgres://apprentice:replace-with-a-long-database-password@apprentice-postgres:5432/apprentice
---
# One address for the workers. A Service balances connections, not calls: a worker stays on
# one replica until its connection drops, then reconnects to any ready one.
apiVersion: v1
kind: Service
metadata:
  name: apprentice
  labels:
    app: apprentice-server
spec:
  selector:
    app: apprentice-server
    storage: postgres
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
kind: Deployment
metadata:
  name: apprentice-server
spec:
  replicas: 2
  selector:
    matchLabels:
      app: apprentice-server
      storage: postgres
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app: apprentice-server
        storage: postgres
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      # Above shutdown_grace_seconds (10): calls drain, then the process exits before SIGKILL.
      terminationGracePeriodSeconds: 30
      # Replicas on different nodes where the cluster has them.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app: apprentice-server
              storage: postgres
      initContainers:
        # Starts the server once the database accepts connections. A server that cannot reach
        # its database at start exits non-zero; this spares the restarts' back-off. pg_isready
        # neither logs in nor prints the URL. If it cannot read the URL (exit 3), the server
        # starts and says what is wrong.
        - name: wait-for-database
          image: postgres:16
          command:
            - sh
            - -c
            - |
              until pg_isready -q -t 3 -d "$APPRENTICE_DATABASE_URL"; do
                [ $? -eq 3 ] && exit 0
                echo "waiting for the database"
                sleep 2
              done
          env:
            - name: APPRENTICE_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: apprentice-tokens
                  key: database-url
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
            - name: APPRENTICE_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: apprentice-tokens
                  key: database-url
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
        - name: data
          emptyDir: {}
        - name: config
          configMap:
            name: apprentice-config
---
# Voluntary disruptions (node drains, upgrades) leave one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: apprentice-server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app: apprentice-server
      storage: postgres
