# Sim workers: a headless Service (no virtual IP: DNS answers `sim` with the address of
# every ready pod, which is what the trainer's CHASER_SIMS=dns+http://sim:8100 reads)
# and a Deployment. Scale with `kubectl scale deployment/sim --replicas=N`; a trainer
# started after that uses them all. One pod is about one core (requests.cpu: 1).
apiVersion: v1
kind: Service
metadata:
  name: sim
  labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: sim}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: sim}
  ports:
    - name: http
      port: 8100
      targetPort: http
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sim
  labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: sim}
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: sim}
  template:
    metadata:
      labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: sim}
    spec:
      # Longer than the server's 30 s graceful timeout: in-flight steps finish.
      terminationGracePeriodSeconds: 35
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001}
      containers:
        - name: sim
          image: chaser-sim:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8100
          env:
            - name: CHASER_TOKEN
              valueFrom:
                secretKeyRef: {name: chaser-token, key: token, optional: true}
            - {name: CHASER_SIM_HOST, value: "0.0.0.0"}
            - {name: CHASER_SIM_PORT, value: "8100"}
            - {name: CHASER_SIM_THREADS, value: "8"}
            - {name: CHASER_SIM_MAX_ENVS, value: "64"}
            - {name: CHASER_DETECTOR_URL, value: "http://detector:8200"}
          readinessProbe:
            httpGet: {path: /healthz, port: 8100}
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet: {path: /healthz, port: 8100}
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {memory: 2Gi}
          securityContext: {allowPrivilegeEscalation: false}
