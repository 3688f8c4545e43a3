# cert-manager (https://cert-manager.io) makes the Secret apprentice-tls, of type
# kubernetes.io/tls: tls.crt and tls.key for the server, ca.crt for the clients.
apiVersion: cert-manager.io/v1
kind: Issuer
metadata:
  name: apprentice-selfsigned
spec:
  selfSigned: {}
---
# The CA the clients trust (its ca.crt), made once by the self-signed issuer.
apiVersion: cert-manager.io/v1
kind: Certificate
metadata:
  name: apprentice-ca
spec:
  isCA: true
  commonName: apprentice CA
  secretName: apprentice-ca
  privateKey:
    algorithm: ECDSA
    size: 256
  issuerRef:
    name: apprentice-selfsigned
    kind: Issuer
---
apiVersion: cert-manager.io/v1
kind: Issuer
metadata:
  name: apprentice-ca
spec:
  ca:
    secretName: apprentice-ca
---
# The server's certificate: for the Service's names, and for 127.0.0.1, which the readiness
# probe (`apprentice health` in the pod) dials.
apiVersion: cert-manager.io/v1
kind: Certificate
metadata:
  name: apprentice-tls
spec:
  secretName: apprentice-tls
  duration: 2160h
  renewBefore: 720h
  dnsNames:
    - apprentice
    - apprentice.default.svc
    - apprentice.default.svc.cluster.local
  ipAddresses:
    - 127.0.0.1
  privateKey:
    algorithm: ECDSA
    size: 256
  usages:
    - server auth
  issuerRef:
    name: apprentice-ca
    kind: Issuer
