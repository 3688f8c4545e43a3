# The Job and the workers dial https:// and trust the Secret's ca.crt (only that key is
# mounted: the server's key stays with the server).
apiVersion: batch/v1
kind: Job
metadata:
  name: apprentice-create-run
spec:
  template:
    spec:
      containers:
        - name: create-run
          env:
            - name: APPRENTICE_SERVER
              value: https://apprentice:50051
            - name: APPRENTICE_CA_FILE
              value: /etc/apprentice-tls/ca.crt
          volumeMounts:
            - name: tls-ca
              mountPath: /etc/apprentice-tls
              readOnly: true
      volumes:
        - name: tls-ca
          secret:
            secretName: apprentice-tls
            items:
              - key: ca.crt
                path: ca.crt
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: apprentice-workers
spec:
  template:
    spec:
      containers:
        - name: worker
          env:
            - name: APPRENTICE_SERVER
              value: https://apprentice:50051
            - name: APPRENTICE_CA_FILE
              value: /etc/apprentice-tls/ca.crt
          volumeMounts:
            - name: tls-ca
              mountPath: /etc/apprentice-tls
              readOnly: true
      volumes:
        - name: tls-ca
          secret:
            secretName: apprentice-tls
            items:
              - key: ca.crt
                path: ca.crt
