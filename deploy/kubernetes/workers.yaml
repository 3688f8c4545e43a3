# Creates the run once, then rollout workers that scale out:
#   kubectl scale deployment apprentice-workers --replicas=8
apiVersion: batch/v1
kind: Job
metadata:
  name: apprentice-create-run
spec:
  backoffLimit: 10
  template:
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: create-run
          image: apprentice:latest
          args: ["create-run", "--if-absent", "/etc/apprentice/track-dagger.json"]
          env:
            - name: APPRENTICE_SERVER
              value: http://apprentice:50051
            - name: APPRENTICE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: apprentice-tokens
                  key: admin
          volumeMounts:
            - name: config
              mountPath: /etc/apprentice
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: apprentice-config
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: apprentice-workers
spec:
  replicas: 2
  selector:
    matchLabels:
      app: apprentice-worker
  template:
    metadata:
      labels:
        app: apprentice-worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: worker
          image: apprentice:latest
          args: ["worker", "--run-name", "track-dagger"]
          env:
            - name: APPRENTICE_SERVER
              value: http://apprentice:50051
            - name: APPRENTICE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: apprentice-tokens
                  key: worker
