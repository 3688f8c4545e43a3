# The server and the workers of ../server.yaml and ../workers.yaml over TLS:
#   kubectl apply -k deploy/kubernetes/tls/
# The certificate is cert-manager's (certificate.yaml: a CA of the cluster's own and the
# server's certificate, renewed before it expires; the server reloads it without a restart).
# Without cert-manager, leave certificate.yaml out of `resources` and make the Secret yourself:
#   apprentice tls self-signed --out tls --host apprentice --host apprentice.default.svc --host 127.0.0.1
#   kubectl create secret generic apprentice-tls --type=kubernetes.io/tls \
#     --from-file=tls.crt=tls/cert.pem --from-file=tls.key=tls/key.pem --from-file=ca.crt=tls/ca.pem
# Behind an ingress that terminates TLS itself, use ../server.yaml as it is instead
# (docs/operations.md, "TLS").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../server.yaml
  - ../workers.yaml
  - certificate.yaml
patches:
  - path: server-tls.yaml
  - path: workers-tls.yaml
