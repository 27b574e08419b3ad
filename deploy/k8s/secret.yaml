# Bearer tokens. Replace both values (e.g. `openssl rand -hex 32`) before applying.
apiVersion: v1
kind: Secret
metadata:
  name: fetalfarm-tokens
  labels:
    app.kubernetes.io/name: fetalfarm
type: Opaque
stringData:
  worker-token: change-me-worker
  client-token: change-me-client
