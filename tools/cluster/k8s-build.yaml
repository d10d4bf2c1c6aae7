# A distributed `porepatch build` on Kubernetes (README, "Building on a cluster"):
# an Indexed Job of N units (JOB_COMPLETION_INDEX = the unit index) and a reducer Job.
#
#   kubectl create secret generic porepatch-store \
#     --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=... \
#     --from-literal=AWS_REGION=us-east-1        # plus AWS_ENDPOINT_URL for a non-AWS S3
#   kubectl apply -f tools/cluster/k8s-build.yaml
#
# Edit before applying: the image (porepatch binary on PATH, this directory at
# /opt/porepatch/tools/cluster), the workspace volume, PP_STORE, PP_REF, and PP_UNITS, which
# must equal the units Job's `completions`. Every value of PP_BUILD_ARGS must be the same in
# both Jobs. A unit pod that fails is retried on its own index (backoffLimitPerIndex); the
# reducer retries while units are missing (PP_COMMIT_WAIT_SECONDS) and exits 5 if some never
# finish; re-apply the units Job to run what is missing, as `porepatch build --plan` shows.
apiVersion: batch/v1
kind: Job
metadata:
  name: porepatch-units
  labels: {app: porepatch, role: unit}
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 2
  maxFailedIndexes: 8
  template:
    metadata:
      labels: {app: porepatch, role: unit}
    spec:
      restartPolicy: Never
      containers:
        - name: unit
          image: porepatch:latest
          command: ["bash", "/opt/porepatch/tools/cluster/unit.sh"]
          env:
            - {name: PP_WORKSPACE, value: /data/ws}
            - {name: PP_STORE, value: "s3://my-bucket/porepatch"}
            - {name: PP_UNITS, value: "8"}
            - {name: PP_BUILD_ARGS, value: ""}
          envFrom:
            - secretRef: {name: porepatch-store}
          resources:
            requests: {cpu: "8", memory: 32Gi}
          volumeMounts:
            - {name: workspace, mountPath: /data/ws, readOnly: true}
      volumes:
        - name: workspace
          persistentVolumeClaim: {claimName: porepatch-workspace, readOnly: true}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: porepatch-commit
  labels: {app: porepatch, role: reducer}
spec:
  backoffLimit: 3
  template:
    metadata:
      labels: {app: porepatch, role: reducer}
    spec:
      restartPolicy: Never
      containers:
        - name: commit
          image: porepatch:latest
          command: ["bash", "/opt/porepatch/tools/cluster/commit.sh"]
          env:
            - {name: PP_WORKSPACE, value: /data/ws}
            - {name: PP_STORE, value: "s3://my-bucket/porepatch"}
            - {name: PP_UNITS, value: "8"}
            - {name: PP_REF, value: v1}
            - {name: PP_BUILD_ARGS, value: ""}
            - {name: PP_COMMIT_WAIT_SECONDS, value: "7200"}
            - {name: PP_COMMIT_POLL_SECONDS, value: "300"}
          envFrom:
            - secretRef: {name: porepatch-store}
          resources:
            requests: {cpu: "2", memory: 8Gi}
          volumeMounts:
            - {name: workspace, mountPath: /data/ws, readOnly: true}
      volumes:
        - name: workspace
          persistentVolumeClaim: {claimName: porepatch-workspace, readOnly: true}
