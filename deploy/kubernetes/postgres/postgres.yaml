# PostgreSQL 16 for the replicated setup: one instance with a persistent volume.
#   kubectl apply -f deploy/kubernetes/postgres/ -f deploy/kubernetes/workers.yaml
# A managed PostgreSQL (Amazon RDS, Google Cloud SQL, Azure Database for PostgreSQL) can replace
# it: delete this file, create the database and its user there, and put its URL in the Secret
# apprentice-tokens (key database-url) of server.yaml next to this file.
# This instance has no replication and no backups: losing its volume loses every run.
#
# Replace the password before use. server.yaml's database-url carries the same password.
apiVersion: v1
kind: Secret
metadata:
  name: apprentice-postgres
type: Opaque
stringData:
  password: replace-with-a-long-database-password
---
# Headless: the name apprentice-postgres resolves to the pod once it is ready.
apiVersion: v1
kind: Service
metadata:
  name: apprentice-postgres
  labels:
    app: apprentice-postgres
spec:
  clusterIP: None
  selector:
    app: apprentice-postgres
  ports:
    - name: postgres
      port: 5432
      targetPort: 5432
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: apprentice-postgres
spec:
  serviceName: apprentice-postgres
  replicas: 1
  selector:
    matchLabels:
      app: apprentice-postgres
  template:
    metadata:
      labels:
        app: apprentice-postgres
    spec:
      # The image's postgres user.
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        fsGroup: 999
      terminationGracePeriodSeconds: 60
      containers:
        - name: postgres
          image: postgres:16
          env:
            - name: POSTGRES_USER
              value: apprentice
            - name: POSTGRES_DB
              value: apprentice
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: apprentice-postgres
                  key: password
            # A folder below the mount point: a fresh volume's root may hold lost+found.
            - name: PGDATA
              value: /var/lib/postgresql/data/pgdata
          ports:
            - name: postgres
              containerPort: 5432
          readinessProbe:
            exec:
              # Over TCP: during its first initialisation the image runs a server on the socket only.
              command: ["pg_isready", "-h", "127.0.0.1", "-U", "apprentice", "-d", "apprentice"]
            periodSeconds: 5
            timeoutSeconds: 5
          lifecycle:
            # Kubernetes stops with SIGTERM, which PostgreSQL takes as a smart shutdown (wait for
            # every client to leave). A fast shutdown ends the sessions and checkpoints.
            preStop:
              exec:
                command: ["sh", "-c", "pg_ctl -D \"$PGDATA\" -m fast -w -t 50 stop"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/postgresql/data
            - name: shm
              mountPath: /dev/shm
      volumes:
        # Parallel queries use shared memory; a pod's default /dev/shm is 64 MiB.
        - name: shm
          emptyDir:
            medium: Memory
            sizeLimit: 256Mi
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 10Gi
