<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-30.041878" y="-119.233574" z="11.495356" active="1" name="chin"/>
 <point x="-53.516594" y="-68.479549" z="34.879510" active="1" name="mouth_left"/>
 <point x="-2.900738" y="-70.581495" z="27.781453" active="1" name="mouth_right"/>
 <point x="-24.716377" y="-40.344903" z="64.676994" active="1" name="nose_tip"/>
 <point x="-75.640660" y="7.426485" z="32.700954" active="1" name="left_eye_left"/>
 <point x="-44.676819" y="3.941484" z="45.274105" active="1" name="left_eye_right"/>
 <point x="-25.790209" y="7.754585" z="54.973825" active="1" name="nose_bridge"/>
 <point x="-11.031693" y="4.454338" z="41.837297" active="1" name="right_eye_left"/>
 <point x="15.877923" y="10.342245" z="23.140029" active="1" name="right_eye_right"/>
</PickedPoints>
