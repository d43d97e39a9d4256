from fastapi import APIRouter, HTTPException
from sqlalchemy import select

from backend import auth
from backend.api.deps import DB, Admin, Id
from backend.db import Token
from backend.schemas import TokenCreated, TokenIn, TokenOut

router = APIRouter(prefix="/tokens", tags=["tokens"])


@router.post("", response_model=TokenCreated, status_code=201, summary="Make a token (shown once)")
def create_token(item: TokenIn, db: DB, who: Admin) -> TokenCreated:
    row, token = auth.create(db, item.name, item.role, who.name)
    return TokenCreated(**TokenOut.model_validate(row, from_attributes=True).model_dump(), token=token)


@router.get("", response_model=list[TokenOut], summary="Every token, revoked ones too (never the tokens themselves)")
def list_tokens(db: DB, _: Admin) -> list[Token]:
    return list(db.scalars(select(Token).order_by(Token.id)))


@router.delete("/{token_id}", response_model=TokenOut, summary="Revoke a token")
def revoke_token(token_id: Id, db: DB, _: Admin) -> Token:
    row = auth.revoke(db, token_id)
    if row is None:
        raise HTTPException(404, f"no token {token_id}")
    return row
