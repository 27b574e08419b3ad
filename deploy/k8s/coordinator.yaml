# The coordinator: one replica with its SQLite store on a persistent volume. A restart (or a
# reschedule onto another node with the same volume) resumes every unfinished job.
apiVersion: v1
kind: Service
metadata:
  name: fetalfarm-coordinator
  labels:
    app.kubernetes.io/name: fetalfarm
    app.kubernetes.io/component: coordinator
spec:
  selector:
    app.kubernetes.io/name: fetalfarm
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 7070
      targetPort: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: fetalfarm-coordinator
  labels:
    app.kubernetes.io/name: fetalfarm
    app.kubernetes.io/component: coordinator
spec:
  serviceName: fetalfarm-coordinator
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: fetalfarm
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fetalfarm
        app.kubernetes.io/component: coordinator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
    spec:
      securityContext:
        runAsUser: 65534
        runAsGroup: 65534
        fsGroup: 65534
      terminationGracePeriodSeconds: 30
      containers:
        - name: coordinator
          image: fetalfarm:0.1.0
          # --insecure: the kubelet's gRPC probes below cannot speak TLS, and the traffic
          # stays on the cluster network. For TLS: mount a kubernetes.io/tls Secret, give
          # --tls-cert/--tls-key instead of --insecure, make the probes
          # `exec: ["/usr/local/bin/fetalfarm", "health", "--coordinator",
          # "https://localhost:7070", "--ca", CA]`, and the workers' --coordinator https://
          # with --ca. Tokens: `deploy/make-tokens.sh k8s | kubectl apply -f -`, read from the
          # environment below, not from a Secret volume (FETALFARM_*_TOKEN_FILE): a token file
          # must be readable by its owner only (refused otherwise), and a Secret volume's files
          # belong to root, or with fsGroup (above) are group-readable whatever defaultMode
          # says. A root container mounting one must give it `defaultMode: 0400`.
          args: ["serve", "--listen", "0.0.0.0:7070", "--db", "/data/fetalfarm.db",
                 "--metrics", "0.0.0.0:9090", "--no-worker-grace", "300", "--insecure"]
          ports:
            - name: grpc
              containerPort: 7070
            - name: metrics
              containerPort: 9090
          env:
            - name: FETALFARM_WORKER_TOKEN
              valueFrom:
                secretKeyRef:
                  name: fetalfarm-tokens
                  key: worker-token
            - name: FETALFARM_CLIENT_TOKEN
              valueFrom:
                secretKeyRef:
                  name: fetalfarm-tokens
                  key: client-token
            - name: RUST_LOG
              value: info
          readinessProbe:
            grpc:
              port: 7070
            periodSeconds: 5
          # Alive while the process answers on its port: a damaged store makes gRPC health
          # NOT_SERVING (not ready, so no traffic), and restarting cannot mend the file.
          livenessProbe:
            tcpSocket:
              port: 7070
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
