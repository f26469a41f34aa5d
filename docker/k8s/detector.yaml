# The detector: a Deployment behind an ordinary Service (`detector`, port 8200), which
# the sim pods reach as CHASER_DETECTOR_URL=http://detector:8200. Stateless: add
# replicas freely; the Service spreads the sims' connections over them.
apiVersion: v1
kind: Service
metadata:
  name: detector
  labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: detector}
spec:
  selector: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: detector}
  ports:
    - name: http
      port: 8200
      targetPort: http
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: detector
  labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: detector}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: detector}
  template:
    metadata:
      labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: detector}
    spec:
      terminationGracePeriodSeconds: 20
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001}
      containers:
        - name: detector
          image: chaser-detector:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8200
          env:
            - name: CHASER_TOKEN
              valueFrom:
                secretKeyRef: {name: chaser-token, key: token, optional: true}
            - {name: CHASER_DETECTOR_HOST, value: "0.0.0.0"}
            - {name: CHASER_DETECTOR_PORT, value: "8200"}
            - {name: CHASER_DETECTOR_WORKERS, value: "1"}
            - {name: CHASER_DETECTOR_THREADS, value: "4"}
          readinessProbe:
            httpGet: {path: /healthz, port: 8200}
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet: {path: /healthz, port: 8200}
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {memory: 2Gi}
          securityContext: {allowPrivilegeEscalation: false}
