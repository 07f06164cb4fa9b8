#!/usr/bin/env python3
"""Where the turn rate is readable along the answer: ridge regression from a checkpoint's hidden
states (after each text layer) to angular_z, at the last prompt position (which predicts the
first answer token) and one position later (the teacher-forced linear_x bin token appended,
which predicts the second). Go-to frames only; train / val split of splits.json. Used for
docs/recipes.md "The turn rate first".

    python research/probes/probe_answer_position.py DATA CHECKPOINT CONTRACT.json
"""
import json,sys,numpy as np,torch
from PIL import Image
from transformers import AutoProcessor, Idefics3ForConditionalGeneration
from probe_steering import ridge
d,m,contract=sys.argv[1:4]
proc=AutoProcessor.from_pretrained(m); proc.image_processor.size={'longest_edge':256}
model=Idefics3ForConditionalGeneration.from_pretrained(m).eval()
cj=json.load(open(contract)); c=cj['codec']; ids=c['token_ids']; R=c['ranges']; nb=c['n_bins']
def tok(v,r): x=(v-r['min'])/(r['max']-r['min']); return ids[min(nb-1,max(0,int(x*nb)))]
rows=[json.loads(l) for l in open(d+'/frames.jsonl')]; rows=[r for r in rows if ' the ' in r['instruction']]
val=set(json.load(open(d+'/splits.json'))['val'])
A,B=[],[]
with torch.no_grad():
  for r in rows:
    im=Image.open(f"{d}/{r['image']}").convert('RGB')
    msgs=[{"role":"user","content":[{"type":"image"},{"type":"text","text":r['instruction']}]}]
    x=proc(text=proc.apply_chat_template(msgs,add_generation_prompt=True),images=[im],return_tensors='pt')
    ii=torch.cat([x['input_ids'],torch.tensor([[tok(r['action'][0],R[0])]])],1)
    o=model(input_ids=ii,pixel_values=x['pixel_values'],attention_mask=torch.ones_like(ii),output_hidden_states=True)
    A.append(torch.stack([h[0,-2] for h in o.hidden_states]).numpy()); B.append(torch.stack([h[0,-1] for h in o.hidden_states]).numpy())
y=np.array([r['action'][1] for r in rows]); tn=np.array([r['episode'] not in val for r in rows])
print('const',round(float(np.abs(np.median(y[tn])-y[~tn]).mean()),4))
for nm,v in (('last prompt',A),('linear token',B)):
  v=np.stack(v); print(nm,[round(min(float(np.abs(ridge(v[tn,i],y[tn],v[~tn,i],lam)-y[~tn]).mean()) for lam in (1,10,100,1000)),4) for i in range(v.shape[1])])
