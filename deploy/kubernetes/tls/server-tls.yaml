# The server over TLS: the Secret's files mounted, their paths in the environment, and the
# probes over TLS. The kubelet's own gRPC probe speaks plaintext only, so readiness asks
# `apprentice health` in the pod (grpc.health.v1 over TLS, trusting the Secret's ca.crt);
# liveness is the same /healthz over HTTPS (the kubelet does not check the certificate).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: apprentice-server
spec:
  template:
    spec:
      containers:
        - name: server
          env:
            - name: APPRENTICE_TLS_CERT
              value: /etc/apprentice-tls/tls.crt
            - name: APPRENTICE_TLS_KEY
              value: /etc/apprentice-tls/tls.key
          readinessProbe:
            grpc: null
            exec:
              command:
                - apprentice
                - health
                - --server
                - https://127.0.0.1:50051
                - --ca-file
                - /etc/apprentice-tls/ca.crt
            periodSeconds: 5
            timeoutSeconds: 5
          livenessProbe:
            httpGet:
              path: /healthz
              port: 8080
              scheme: HTTPS
          volumeMounts:
            - name: tls
              mountPath: /etc/apprentice-tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: apprentice-tls
