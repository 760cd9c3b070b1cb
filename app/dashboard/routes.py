"""Dashboard pages (HTML) and their static assets; nothing is fetched from another origin."""

from __future__ import annotations

import typing
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from app.schemas.configs import DEFAULT_PRESET
from app.schemas.jobs import TRAINING_KINDS, JobKind, JobStatus
from learning.algos.registry import ALGORITHMS
from learning.models.registry import POLICY_TYPES
from learning.spec import DEFAULT_POLICY_TYPE
from learning.train.config import PRESETS

HERE = Path(__file__).parent
templates = Jinja2Templates(directory=HERE / "templates")
router = APIRouter(prefix="/ui", include_in_schema=False)

CSP = (
    "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; "
    "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)
"""Only this server's own assets: a page can fetch nothing from a CDN or anywhere else."""

PAGES = {
    "datasets": "Datasets",
    "jobs": "Jobs",
    "policies": "Policies",
    "envs": "Environments",
}


FORM_CHOICES = {
    "algorithms": list(ALGORITHMS),
    "presets": [DEFAULT_PRESET, *(p for p in PRESETS if p != DEFAULT_PRESET)],
    "policy_types": [DEFAULT_POLICY_TYPE, *(t for t in POLICY_TYPES if t != DEFAULT_POLICY_TYPE)],
    "statuses": list(typing.get_args(JobStatus)),
    "kinds": list(typing.get_args(JobKind)),
    "training_kinds": list(TRAINING_KINDS),
}


def page(request: Request, template: str, section: str, **context: object) -> HTMLResponse:
    response = templates.TemplateResponse(
        request,
        template,
        {"section": section, "pages": PAGES, "auth_enabled": request.app.state.auth_enabled,
         **FORM_CHOICES, **context},
    )
    response.headers["Content-Security-Policy"] = CSP
    response.headers["Cache-Control"] = "no-store"
    return response


@router.get("", response_class=HTMLResponse)
def home() -> RedirectResponse:
    return RedirectResponse("/ui/jobs")


@router.get("/datasets", response_class=HTMLResponse)
def datasets_page(request: Request) -> HTMLResponse:
    return page(request, "datasets.html", "datasets")


@router.get("/datasets/{dataset_id}", response_class=HTMLResponse)
def dataset_page(request: Request, dataset_id: str) -> HTMLResponse:
    return page(request, "dataset.html", "datasets", dataset_id=dataset_id)


@router.get("/jobs", response_class=HTMLResponse)
def jobs_page(request: Request) -> HTMLResponse:
    return page(request, "jobs.html", "jobs")


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
def job_page(request: Request, job_id: str) -> HTMLResponse:
    return page(request, "job.html", "jobs", job_id=job_id)


@router.get("/policies", response_class=HTMLResponse)
def policies_page(request: Request) -> HTMLResponse:
    return page(request, "policies.html", "policies")


@router.get("/policies/{name}", response_class=HTMLResponse)
def policy_page(request: Request, name: str) -> HTMLResponse:
    return page(request, "policy.html", "policies", policy_name=name)


@router.get("/envs", response_class=HTMLResponse)
def envs_page(request: Request) -> HTMLResponse:
    return page(request, "envs.html", "envs")


def install_dashboard(app: FastAPI) -> None:
    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=HERE / "static"), name="dashboard-static")

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/ui/jobs")
