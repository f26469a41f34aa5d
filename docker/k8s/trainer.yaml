# The trainer: a Job that trains against every ready sim pod (it waits until
# CHASER_SIMS_MIN of them are in DNS) and keeps its run on a PersistentVolumeClaim.
# A pod that dies is retried by the Job and resumes from the last checkpoint.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: chaser-runs
  labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: trainer}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 5Gi}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: trainer
  labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: trainer}
spec:
  backoffLimit: 6
  template:
    metadata:
      labels: {app.kubernetes.io/name: chaser, app.kubernetes.io/component: trainer}
    spec:
      restartPolicy: OnFailure
      # fsGroup makes the claim writable by the non-root user.
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: trainer
          image: chaser-trainer:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: CHASER_TOKEN
              valueFrom:
                secretKeyRef: {name: chaser-token, key: token, optional: true}
            - {name: CHASER_SIMS, value: "dns+http://sim:8100"}
            - {name: CHASER_SIMS_MIN, value: "4"}
            - {name: CHASER_SIMS_WAIT_S, value: "120"}
            - {name: CHASER_TRAIN_OUT, value: /runs/train}
            - {name: CHASER_TRAIN_STEPS, value: "200000"}
            - {name: CHASER_TRAIN_ENVS, value: "8"}
          volumeMounts:
            - {name: runs, mountPath: /runs}
          resources:
            requests: {cpu: "1", memory: 1Gi}
          securityContext: {allowPrivilegeEscalation: false}
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: chaser-runs}
