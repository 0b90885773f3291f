openapi: 3.1.0
info:
  title: Puppeteer3D API
  description: Rig static 3D models (skeleton + skinning) and animate them from a reference video. Every error is RFC 9457
    application/problem+json with a stable `code`.
  version: 1.0.0
paths:
  /v1/uploads:
    post:
      tags:
      - uploads
      summary: Upload a mesh, rigged GLB or video
      operationId: create_upload_v1_uploads_post
      requestBody:
        content:
          multipart/form-data:
            schema:
              properties:
                file:
                  type: string
                  format: binary
              type: object
              required:
              - file
        required: true
      responses:
        '201':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Upload'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /v1/uploads/{upload_id}:
    get:
      tags:
      - uploads
      summary: An upload's type, size, checksum and probe results
      operationId: get_upload_v1_uploads__upload_id__get
      parameters:
      - name: upload_id
        in: path
        required: true
        schema:
          type: string
          title: Upload Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Upload'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs:
    post:
      tags:
      - jobs
      summary: Create a rig, animate, pipeline or render job
      operationId: create_job_v1_jobs_post
      requestBody:
        required: true
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/JobCreate'
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
          headers:
            Location:
              schema:
                type: string
            Retry-After:
              schema:
                type: integer
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
    get:
      tags:
      - jobs
      summary: List jobs, newest first
      operationId: list_jobs_v1_jobs_get
      parameters:
      - name: status
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            pattern: ^(queued|running|succeeded|failed|cancelled)$
          - type: 'null'
          title: Status
      - name: type
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            pattern: ^(rig|animate|pipeline|render)$
          - type: 'null'
          title: Type
      - name: ids
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 4000
          - type: 'null'
          description: comma-separated job ids
          title: Ids
        description: comma-separated job ids
      - name: page_size
        in: query
        required: false
        schema:
          type: integer
          maximum: 100
          minimum: 1
          default: 20
          title: Page Size
      - name: page_token
        in: query
        required: false
        schema:
          anyOf:
          - type: string
            maxLength: 512
          - type: 'null'
          title: Page Token
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobList'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs/{job_id}:
    get:
      tags:
      - jobs
      summary: A job's status, progress and outputs
      operationId: get_job_v1_jobs__job_id__get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
        '304':
          description: Not modified (If-None-Match)
  /v1/jobs/{job_id}:cancel:
    post:
      tags:
      - jobs
      summary: Cancel a queued or running job
      operationId: cancel_job_v1_jobs__job_id__cancel_post
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      responses:
        '202':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
  /v1/jobs/{job_id}/outputs/{name}:
    get:
      tags:
      - jobs
      summary: Download one output
      operationId: download_output_v1_jobs__job_id__outputs__name__get
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          title: Job Id
      - name: name
        in: path
        required: true
        schema:
          type: string
          title: Name
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema: {}
            application/octet-stream: {}
        default:
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
          description: Problem details
        '307':
          description: Redirect to a presigned URL
  /healthz:
    get:
      tags:
      - health
      summary: The process is up
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
  /readyz:
    get:
      tags:
      - health
      summary: Database, broker and blob store reachable
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        default:
          description: Problem details
          content:
            application/problem+json: {}
            application/json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Service Unavailable
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
components:
  schemas:
    Health:
      properties:
        status:
          type: string
          enum:
          - ok
          - unavailable
          title: Status
        checks:
          additionalProperties:
            type: string
          type: object
          title: Checks
      type: object
      required:
      - status
      title: Health
    Job:
      properties:
        id:
          type: string
          title: Id
        type:
          type: string
          enum:
          - rig
          - animate
          - pipeline
          - render
          title: Type
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - cancelled
          title: Status
        stage:
          anyOf:
          - type: string
          - type: 'null'
          title: Stage
        progress:
          type: integer
          maximum: 100.0
          minimum: 0.0
          title: Progress
        queue_position:
          anyOf:
          - type: integer
          - type: 'null'
          title: Queue Position
        eta_seconds:
          anyOf:
          - type: integer
          - type: 'null'
          title: Eta Seconds
        attempts:
          type: integer
          title: Attempts
        inputs:
          additionalProperties: true
          type: object
          title: Inputs
        options:
          additionalProperties: true
          type: object
          title: Options
        outputs:
          items:
            $ref: '#/components/schemas/Output'
          type: array
          title: Outputs
        error:
          anyOf:
          - $ref: '#/components/schemas/JobError'
          - type: 'null'
        created_at:
          type: string
          format: date-time
          title: Created At
        started_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Started At
        finished_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Finished At
        expires_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Expires At
        links:
          additionalProperties:
            type: string
          type: object
          title: Links
      type: object
      required:
      - id
      - type
      - status
      - stage
      - progress
      - queue_position
      - eta_seconds
      - attempts
      - inputs
      - options
      - outputs
      - error
      - created_at
      - started_at
      - finished_at
      - expires_at
      - links
      title: Job
    JobCreate:
      properties:
        type:
          type: string
          enum:
          - rig
          - animate
          - pipeline
          - render
          title: Type
        inputs:
          $ref: '#/components/schemas/JobInputs'
        options:
          additionalProperties: true
          type: object
          title: Options
          description: 'per type: RigOptions, AnimateOptions, PipelineOptions or RenderOptions'
      additionalProperties: false
      type: object
      required:
      - type
      - inputs
      title: JobCreate
    JobError:
      properties:
        code:
          type: string
          title: Code
        message:
          type: string
          title: Message
      type: object
      required:
      - code
      - message
      title: JobError
    JobInputs:
      properties:
        mesh:
          anyOf:
          - type: string
            maxLength: 64
          - type: 'null'
          title: Mesh
          description: upload id of a mesh (rig, pipeline, render)
        rig:
          anyOf:
          - type: string
            maxLength: 64
          - type: 'null'
          title: Rig
          description: upload id of a rigged GLB, or the id of a succeeded rig job (animate)
        video:
          anyOf:
          - type: string
            maxLength: 64
          - type: 'null'
          title: Video
          description: upload id of a video (animate, pipeline)
      additionalProperties: false
      type: object
      title: JobInputs
    JobList:
      properties:
        jobs:
          items:
            $ref: '#/components/schemas/Job'
          type: array
          title: Jobs
        next_page_token:
          anyOf:
          - type: string
          - type: 'null'
          title: Next Page Token
      type: object
      required:
      - jobs
      - next_page_token
      title: JobList
    Output:
      properties:
        name:
          type: string
          title: Name
        kind:
          type: string
          title: Kind
        media_type:
          type: string
          title: Media Type
        bytes:
          type: integer
          title: Bytes
        sha256:
          type: string
          title: Sha256
        url:
          type: string
          title: Url
        expires_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Expires At
      type: object
      required:
      - name
      - kind
      - media_type
      - bytes
      - sha256
      - url
      title: Output
    Problem:
      properties:
        type:
          type: string
          title: Type
        title:
          type: string
          title: Title
        status:
          type: integer
          title: Status
        code:
          type: string
          title: Code
        detail:
          anyOf:
          - type: string
          - type: 'null'
          title: Detail
        instance:
          anyOf:
          - type: string
          - type: 'null'
          title: Instance
      type: object
      required:
      - type
      - title
      - status
      - code
      title: Problem
      description: RFC 9457 problem details (media type application/problem+json).
    Upload:
      properties:
        id:
          type: string
          title: Id
        kind:
          type: string
          enum:
          - mesh
          - rig
          - video
          title: Kind
        format:
          type: string
          title: Format
        media_type:
          type: string
          title: Media Type
        filename:
          anyOf:
          - type: string
          - type: 'null'
          title: Filename
        bytes:
          type: integer
          title: Bytes
        sha256:
          type: string
          title: Sha256
        metadata:
          additionalProperties: true
          type: object
          title: Metadata
        created_at:
          type: string
          format: date-time
          title: Created At
        expires_at:
          anyOf:
          - type: string
            format: date-time
          - type: 'null'
          title: Expires At
      type: object
      required:
      - id
      - kind
      - format
      - media_type
      - filename
      - bytes
      - sha256
      - metadata
      - created_at
      - expires_at
      title: Upload
