# Workers: stateless, as many replicas as the cluster has room for. On SIGTERM a worker stops
# leasing, finishes its task (at most --drain-timeout s, inside the grace period) and hands
# back what is left; losing one costs only the time of its task.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fetalfarm-worker
  labels:
    app.kubernetes.io/name: fetalfarm
    app.kubernetes.io/component: worker
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: fetalfarm
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fetalfarm
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsUser: 65534
        runAsGroup: 65534
      terminationGracePeriodSeconds: 90
      containers:
        - name: worker
          image: fetalfarm:0.1.0
          command: ["/usr/local/bin/fetalfarm-worker"]
          args: ["--coordinator", "http://fetalfarm-coordinator:7070", "--slots", "1",
                 "--threads", "2", "--health", "0.0.0.0:8080", "--drain-timeout", "60"]
          ports:
            - name: health
              containerPort: 8080
          # The token from the environment, not a Secret volume: a token file must be readable
          # by its owner only, which a Secret's files are not for this non-root user (see
          # coordinator.yaml).
          env:
            - name: FETALFARM_WORKER_TOKEN
              valueFrom:
                secretKeyRef:
                  name: fetalfarm-tokens
                  key: worker-token
            - name: RUST_LOG
              value: info
          readinessProbe:
            grpc:
              port: 8080
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 8080
            periodSeconds: 10
          resources:
            requests:
              cpu: "2"
              memory: 256Mi
            limits:
              memory: 1Gi
