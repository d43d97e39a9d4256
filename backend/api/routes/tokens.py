from fastapi import APIRouter, HTTPException, Request
from sqlalchemy import select

from backend import auth
from backend.api.deps import DB, Admin, Id, Viewer
from backend.db import Token
from backend.schemas import Me, TokenCreated, TokenIn, TokenOut

router = APIRouter(prefix="/tokens", tags=["tokens"])
me_router = APIRouter(tags=["tokens"])


@me_router.get("/me", response_model=Me, summary="Who this token is: name and role (what the console may offer)")
def get_me(who: Viewer) -> Me:
    return Me(name=who.name, role=who.role)


@router.post("", response_model=TokenCreated, status_code=201, summary="Make a token (shown once)")
def create_token(item: TokenIn, db: DB, who: Admin) -> TokenCreated:
    row, token = auth.create(db, item.name, item.role, who.name)
    return TokenCreated(**TokenOut.model_validate(row, from_attributes=True).model_dump(), token=token)


@router.get("", response_model=list[TokenOut], summary="Every token, revoked ones too (never the tokens themselves)")
def list_tokens(db: DB, _: Admin) -> list[Token]:
    return list(db.scalars(select(Token).order_by(Token.id)))


@router.delete("/{token_id}", response_model=TokenOut, summary="Revoke a token",
               description="From now on the token is refused everywhere, its download tickets too; its open live "
                           "WebSockets are closed with code 4401.")
def revoke_token(token_id: Id, db: DB, request: Request, _: Admin) -> Token:
    row = auth.revoke(db, token_id)
    if row is None:
        raise HTTPException(404, f"no token {token_id}")
    request.app.state.hub.revoke_token(token_id)
    return row
